# SE-VLN service: the embedded default (SQLite + Chroma under /data, in-process worker and event bus).
# Build:  docker build -t sevln .            (pass --build-arg TORCH_INDEX_URL=<a CPU wheel index> to avoid the
#                                             multi-GB CUDA build of torch)
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    HF_HUB_OFFLINE=1 \
    TOKENIZERS_PARALLELISM=false

ARG TORCH_INDEX_URL=""
WORKDIR /srv

# The service's packages at the lock's versions (requirements/runtime.txt, written by scripts/lock.sh), the same
# ones scripts/install.sh and CI install: torch's CPU build first, then the lock, then the project itself without
# resolving anything more. Without TORCH_INDEX_URL pip takes PyPI's torch 2.13.0 (the CUDA build, whose nvidia-*
# packages the lock does not pin).
COPY requirements/runtime.txt ./requirements/runtime.txt
RUN if [ -n "$TORCH_INDEX_URL" ]; then \
      pip install --index-url "$TORCH_INDEX_URL" "torch==2.13.0" -c requirements/runtime.txt; \
    else pip install "torch==2.13.0" -c requirements/runtime.txt; fi \
 && pip install -r requirements/runtime.txt
COPY pyproject.toml README.md ./
COPY app ./app
COPY bench ./bench
RUN pip install --no-deps . \
 && pip check \
 && useradd --system --uid 10001 --home-dir /srv sevln \
 && mkdir -p /data && chown sevln /data

USER sevln
ENV SEVLN_VAR_DIR=/data \
    SEVLN_HOST=0.0.0.0 \
    SEVLN_PORT=8000 \
    SEVLN_REQUIRE_KEYS=true
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=5s --start-period=60s \
  CMD python -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"
# The image refuses to start without API keys (SEVLN_REQUIRE_KEYS=true): set SEVLN_API_KEYS.
CMD ["sevln", "serve"]
