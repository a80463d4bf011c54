// The API client: the key (kept in sessionStorage for this tab only) goes in the Authorization header, never in
// a URL; the one exception is the WebSocket `?token=`, which browsers cannot send as a header.

const KEY = "sevln.key";

export function getKey() {
  return sessionStorage.getItem(KEY) || "";
}

export function setKey(key) {
  if (key) sessionStorage.setItem(KEY, key);
  else sessionStorage.removeItem(KEY);
}

/** A failed request: HTTP status, the contract's error code and detail, and a sentence for people. */
export class ApiError extends Error {
  constructor(status, code, detail) {
    super(explain(status, code, detail));
    this.status = status;
    this.code = code;
    this.detail = detail;
  }
}

/** Words for an error of the contract (docs/contract.md "Errors"); `detail` is the server's own sentence. */
export function explain(status, code, detail) {
  const said = detail ? ` The server said: “${detail}”` : "";
  switch (status) {
    case 0:
      return "The server cannot be reached: check that it is running and that this page's address is right.";
    case 401:
      return `The server did not accept the API key: it is missing or unknown. Enter a valid key.${said}`;
    case 403:
      return `The API key is valid, but its role may not do this.${said}`;
    case 404:
      return `Not found.${said}`;
    case 409:
      if (code === "VersionMismatch")
        return (
          "Someone changed this experience after you opened it, so your change was not saved. " +
          `Reload it to see the current version, then make your change again.${said}`
        );
      return `The request conflicts with the current state.${said}`;
    case 413:
      return `The file or body is too large for the server.${said}`;
    case 422:
      return `The server refused the input.${said}`;
    case 503:
      return `A store the server needs is unavailable; nothing was changed. Try again in a moment.${said}`;
    default:
      return `The server answered ${status}${code ? ` ${code}` : ""}.${said}`;
  }
}

function headers(extra) {
  const key = getKey();
  const h = { ...extra };
  if (key) h.Authorization = `Bearer ${key}`;
  return h;
}

async function errorOf(resp) {
  let code = "";
  let detail = "";
  try {
    const body = await resp.json();
    code = body.error || "";
    detail = typeof body.detail === "string" ? body.detail : "";
  } catch {
    /* not the contract's error body */
  }
  return new ApiError(resp.status, code, detail);
}

/** GET/POST/PATCH JSON; throws ApiError. `body` is sent as JSON. */
export async function api(path, { method = "GET", body, signal } = {}) {
  let resp;
  try {
    resp = await fetch(path, {
      method,
      signal,
      headers: headers(body === undefined ? {} : { "Content-Type": "application/json" }),
      body: body === undefined ? undefined : JSON.stringify(body),
    });
  } catch (err) {
    if (err.name === "AbortError") throw err;
    throw new ApiError(0, "", "");
  }
  if (!resp.ok) throw await errorOf(resp);
  return resp.status === 204 ? null : resp.json();
}

export function query(params) {
  const q = new URLSearchParams();
  for (const [k, v] of Object.entries(params)) {
    if (Array.isArray(v)) v.forEach((x) => q.append(k, x));
    else if (v !== "" && v !== null && v !== undefined) q.set(k, String(v));
  }
  const text = q.toString();
  return text ? `?${text}` : "";
}

/** Download a response as a file (fetched with the header, so the key never appears in a URL). */
export async function download(path, filename) {
  let resp;
  try {
    resp = await fetch(path, { headers: headers({}) });
  } catch {
    throw new ApiError(0, "", "");
  }
  if (!resp.ok) throw await errorOf(resp);
  const blob = await resp.blob();
  const url = URL.createObjectURL(blob);
  const a = document.createElement("a");
  a.href = url;
  a.download = filename;
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10_000);
  return blob.size;
}

/** POST a file with upload progress (XHR: fetch has no upload progress events). Resolves to the JSON answer. */
export function upload(path, file, contentType, onProgress) {
  return new Promise((resolve, reject) => {
    const xhr = new XMLHttpRequest();
    xhr.open("POST", path);
    for (const [k, v] of Object.entries(headers({ "Content-Type": contentType }))) xhr.setRequestHeader(k, v);
    xhr.upload.addEventListener("progress", (ev) => {
      if (ev.lengthComputable) onProgress(ev.loaded, ev.total);
    });
    xhr.addEventListener("load", () => {
      let body = null;
      try {
        body = JSON.parse(xhr.responseText);
      } catch {
        /* not JSON */
      }
      if (xhr.status >= 200 && xhr.status < 300) resolve(body);
      else reject(new ApiError(xhr.status, body?.error || "", body?.detail || ""));
    });
    xhr.addEventListener("error", () => reject(new ApiError(0, "", "")));
    xhr.send(file);
  });
}
