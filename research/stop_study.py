"""Closed-loop stop study: can rows of the policy's own state, judged stop-here or go-on by reference paths of other
buildings, tell the built-in policy where to stop? Such a row holds no caption, so it cannot depend on the
building. It chose the shipped stop model (app/core/stopping.py; research/README.md).

usage (from the repository root):
    python -m research.stop_study walk SPLIT N OUT.npz [HALF SCANS]   # stop disabled; HALF a or b of r2r:train
                                                                      # by building, its first SCANS buildings
    python -m research.stop_study eval LEARN.npz TEST.npz [k=..,tau=..] ...    # threshold rules
    python -m research.stop_study ahead LEARN.npz TEST.npz COLS K             # the look-ahead
    python -m research.stop_study radius|back|horizon|sizes|gb|scaled|past|cost ...   # see each cmd_*
A walk lets the policy choose its moves as usual but never stop (until the last allowed step), recording at every
place the state the stop rule reads and whether the place lies within 3 m of the goal. Moves do not depend on the
stop rule, so any stop rule's trajectory is a prefix of the walk and its SR is exact offline; the default rule's
SR on the walk equals the benchmark's no-experience SR.
"""

from __future__ import annotations

import copy
import random
import sys
import time
from dataclasses import replace
from typing import Any

import numpy as np

from app.adapters.embedder import SentenceTransformerEmbedder
from app.core.builtin_policy import BuiltinParams, BuiltinPolicy
from app.core.perception import scene_description
from app.core.policy import DecisionContext
from app.core.stopping import STATE_POLICY_KEY, STOP_FEATURES, stop_regressor
from app.core.topological_map import VerbalTopologicalMap
from app.sim.worlds import open_world
from research.teacher_forced import split_by_building

FEATURES = STOP_FEATURES  # the columns of a walk's rows


def walk(
    world: Any, ep: Any, embedder: Any, max_steps: int = 15
) -> tuple[list[list[float]], list[int], list[int]]:
    """One episode walked by the built-in policy that never stops before its last allowed step
    (`BuiltinParams.walk_on`): per place, the stop state it recorded (STOP_FEATURES), whether the place lies
    within 3 m of the goal, and whether the default policy would have stopped there (the same step decided
    again on a copy of the session's state, so it changes nothing of the walk)."""
    walker = BuiltinPolicy(embedder, replace(BuiltinParams(), walk_on=True))
    default = BuiltinPolicy(embedder, BuiltinParams())
    vmap = VerbalTopologicalMap()
    state: dict[str, Any] = {}
    heading, here = ep.heading, ep.start
    graph = world.graph(ep.scan)
    goal = ep.path[-1]
    rows, at_goal, stops = [], [], []
    for i in range(max_steps):
        obs = world.observe(ep.scan, here, heading)
        vmap.observe(obs, scene_description(obs))
        ctx = DecisionContext(
            step_index=i,
            instruction=ep.instruction,
            landmarks=[],
            observation=obs,
            map=vmap,
            experiences=[],
            policy_state=state,
            max_steps=max_steps,
        )
        before = copy.deepcopy(state)
        decision = walker.decide_sync(ctx)
        probe = default.decide_sync(replace(ctx, policy_state=before))
        state = ctx.policy_state
        row = state[STATE_POLICY_KEY][str(i)]
        rows.append([row[name] for name in FEATURES])
        at_goal.append(int(graph.distance(here, goal) < 3.0))
        stops.append(int(probe.action.type == "stop"))
        if decision.action.type == "stop" or i == max_steps - 1:
            break
        vmap.record(decision)
        nxt = str(decision.action.viewpoint_id)
        heading = world.heading_after_move(ep.scan, here, nxt)
        here = nxt
    return rows, at_goal, stops


def here_texts(obs: Any) -> list[str]:
    """What the policy compares the targets with at a place: its views' texts, its description, its objects."""
    texts = [v.text for v in obs.views if v.text]
    if obs.description:
        texts.append(obs.description)
    if obs.objects:
        texts.append(", ".join(dict.fromkeys(o.name for o in obs.objects)))
    return texts


def warm(world: Any, emb: Any, scans: list[str]) -> None:
    """Embed every text of the scans' viewpoints in large batches (the embedder caches them): batches of
    hundreds cost far less per text than a step's dozen."""
    texts: set[str] = set()
    for scan in scans:
        for vp in world.graph(scan).graph.nodes:
            obs = world.observe(scan, vp, 0.0)
            texts.update(here_texts(obs))
            texts.update(c.text.strip() for c in obs.candidates if c.text and c.text.strip())
    ordered = sorted(texts, key=len)
    for s in range(0, len(ordered), 512):
        emb.embed(ordered[s : s + 512])


def select(split: str, n: int, half: str = "all", scans: int = 0) -> tuple[Any, list[Any]]:
    """The world and the episodes a walk covers: SPLIT in dataset order, or for r2r:train a seeded shuffle's
    half `a` or `b` by building; only the first `scans` buildings met (0: all), then the first n."""
    world = open_world(split)
    eps = world.episodes(split)
    if split == "r2r:train":
        random.Random(0).shuffle(eps)
        a, b = split_by_building(eps)
        eps = {"a": a, "b": b, "all": eps}[half]
    if scans:
        order = list(dict.fromkeys(e.scan for e in eps))[:scans]
        eps = [e for e in eps if e.scan in order]
    return world, eps[:n]


def cmd_walk(split: str, n: int, out: str, half: str = "all", scans: int = 0) -> None:
    import torch

    torch.set_num_threads(1)
    t0 = time.time()
    emb = SentenceTransformerEmbedder()
    world, eps = select(split, n, half, scans)
    warm(world, emb, sorted({e.scan for e in eps}))
    print(f"warmed {len({e.scan for e in eps})} scans in {time.time() - t0:.0f}s", flush=True)
    X, Y, D, E = [], [], [], []
    for j, ep in enumerate(eps):
        rows, y, d = walk(world, ep, emb)
        X += rows
        Y += y
        D += d
        E += [j] * len(rows)
        if j % 200 == 0:
            print(f"{j}/{len(eps)} {time.time() - t0:.0f}s", flush=True)
    np.savez(out, x=np.array(X), y=np.array(Y), d=np.array(D), e=np.array(E))
    print(f"{len(X)} rows from {len(eps)} episodes in {time.time() - t0:.0f}s")


def first_stop(stop: np.ndarray, e: np.ndarray) -> np.ndarray:
    """Index of the row where each episode stops: the first flagged row, else its last row."""
    out = {}
    for i in range(len(e)):
        ep = int(e[i])
        if ep in out:
            continue
        last = i + 1 >= len(e) or e[i + 1] != ep
        if stop[i] or last:
            out[ep] = i
    return np.array([out[k] for k in sorted(out)])


def sr(stop: np.ndarray, y: np.ndarray, e: np.ndarray) -> float:
    return 100.0 * float(y[first_stop(stop, e)].mean())


def knn_prob(xl: np.ndarray, yl: np.ndarray, xt: np.ndarray, k: int, cols: list[int]) -> np.ndarray:
    """P(within 3 m of the goal) of each test row: the share of its k nearest learn rows (standardised
    features) that were."""
    mu, sd = xl[:, cols].mean(0), xl[:, cols].std(0) + 1e-9
    a, b = (xl[:, cols] - mu) / sd, (xt[:, cols] - mu) / sd
    out = np.empty(len(b))
    an = (a * a).sum(1)
    for s in range(0, len(b), 256):
        q = b[s : s + 256]
        d = an[None, :] - 2.0 * q @ a.T  # squared distance less the query's own norm: same order
        idx = np.argpartition(d, k, axis=1)[:, :k]
        out[s : s + 256] = yl[idx].mean(1)
    return out


def cmd_eval(learn: str, test: str, specs: list[str]) -> None:
    zl, zt = np.load(learn), np.load(test)
    xl, yl, xt, yt, et, dt = zl["x"], zl["y"], zt["x"], zt["y"], zt["e"], zt["d"]
    n_ep = len(np.unique(et))
    oracle = 100 * np.mean([yt[et == k].max() for k in np.unique(et)])
    print(
        f"learn {len(xl)} rows, test {len(xt)} rows / {n_ep} episodes; default SR {sr(dt, yt, et):.2f}, oracle {oracle:.2f}"
    )
    for spec in specs:
        kv = dict(p.split("=") for p in spec.split(","))
        k = int(kv.get("k", 64))
        cols = (
            [FEATURES.index(c) for c in kv["cols"].split("+")] if "cols" in kv else list(range(len(FEATURES)))
        )
        p = knn_prob(xl, yl, xt, k, cols)
        for tau in [float(t) for t in kv.get("tau", "0.3+0.4+0.5+0.6").split("+")]:
            mode = kv.get("mode", "replace")
            min_moves = int(kv.get("min", 1))
            if mode == "replace":
                stop = (p >= tau) & (xt[:, 0] >= min_moves)
            elif mode == "or":  # default rule, plus stop early where the rows are confident
                stop = dt.astype(bool) | ((p >= tau) & (xt[:, 0] >= min_moves))
            else:  # "veto": the default rule, but never where the rows say the goal is unlikely
                stop = dt.astype(bool) & (p >= tau)
            steps = xt[first_stop(stop, et), 0].mean()
            print(f"  {spec} tau={tau}: SR {sr(stop, yt, et):.2f}  moves {steps:.2f}")


def final_targets(split: str, half: str, scans: int) -> list[str]:
    from app.core.instruction import split_instruction

    _, eps = select(split, 10**9, half, scans)
    return [split_instruction(e.instruction)[-1].target_text for e in eps]


def goal_knn_prob(
    xl: np.ndarray,
    yl: np.ndarray,
    el: np.ndarray,
    xt: np.ndarray,
    et: np.ndarray,
    sims: np.ndarray,
    m_rows: int,
    k: int,
    cols: list[int],
) -> np.ndarray:
    """As knn_prob, but among the learn rows of the episodes whose final targets read most like the test
    episode's (about m_rows rows: what a session would fetch once by its final target)."""
    mu, sd = xl[:, cols].mean(0), xl[:, cols].std(0) + 1e-9
    a, b = (xl[:, cols] - mu) / sd, (xt[:, cols] - mu) / sd
    rows_of = [np.flatnonzero(el == j) for j in range(int(el.max()) + 1)]
    out = np.empty(len(b))
    for t in np.unique(et):
        order = np.argsort(-sims[t])
        picked, n = [], 0
        for j in order:
            picked.append(rows_of[j])
            n += len(rows_of[j])
            if n >= m_rows:
                break
        pool = np.concatenate(picked)
        sel = np.flatnonzero(et == t)
        d = ((b[sel, None, :] - a[None, pool, :]) ** 2).sum(-1)
        kk = min(k, len(pool) - 1)
        idx = np.argpartition(d, kk, axis=1)[:, :kk]
        out[sel] = yl[pool][idx].mean(1)
    return out


def next_labels(y: np.ndarray, e: np.ndarray) -> np.ndarray:
    """Whether the place after each row's (same episode) was within 3 m of the goal; a walk's last row keeps
    its own."""
    out = y.astype(float).copy()
    same = np.r_[e[1:] == e[:-1], False]
    out[:-1][same[:-1]] = y[1:][same[:-1]]
    return out


def cmd_ahead(learn: str, test: str, colset: str, k: int) -> None:
    """The look-ahead rule: stop (from the second move on) where, over the k nearest learn rows, the place was
    the goal at least as often as the next one was; SR against the default rule, paired."""
    zl, zt = np.load(learn), np.load(test)
    xl, yl, el = zl["x"], zl["y"], zl["e"]
    xt, yt, et, dt = zt["x"], zt["y"], zt["e"], zt["d"]
    cols = [FEATURES.index(c) for c in colset.split("+")]
    here = knn_prob(xl, yl, xt, k, cols)
    ahead = knn_prob(xl, next_labels(yl, el), xt, k, cols)
    stop = (here >= ahead) & (xt[:, 0] >= 2)
    a, b = yt[first_stop(stop, et)], yt[first_stop(dt.astype(bool), et)]
    n = len(a)
    print(
        f"{colset} k={k}: default SR {100 * b.mean():.2f}, look-ahead {100 * a.mean():.2f}, "
        f"paired {100 * (a - b).mean():+.2f} ± {100 * (a - b).std() / np.sqrt(n):.2f} "
        f"({int(((a == 1) & (b == 0)).sum())} gained / {int(((a == 0) & (b == 1)).sum())} lost, {n} episodes)"
    )


def cmd_sizes(learn: str, test: str, colset: str, k: int, sizes: list[int]) -> None:
    """Fig. 4 for the look-ahead: SR on TEST with rows from the first n learn episodes, for each n (0: the
    policy's own rule)."""
    zl, zt = np.load(learn), np.load(test)
    xt, yt, et, dt = zt["x"], zt["y"], zt["e"], zt["d"]
    cols = [FEATURES.index(c) for c in colset.split("+")]
    for n in sizes:
        if n == 0:
            print(f"0 episodes: SR {sr(dt, yt, et):.2f}")
            continue
        keep = zl["e"] < n
        xl, yl, el = zl["x"][keep], zl["y"][keep], zl["e"][keep]
        here = knn_prob(xl, yl, xt, k, cols)
        ahead = knn_prob(xl, next_labels(yl, el), xt, k, cols)
        stop = (here >= ahead) & (xt[:, 0] >= 2)
        print(f"{n} episodes ({int(keep.sum())} rows): SR {sr(stop, yt, et):.2f}", flush=True)


def _here_probs(zl: Any, xt: np.ndarray, n: int, k: int = 256) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For every test row, over the k learn rows (first n learn episodes) nearest it in the shipped scaled
    state: P(the place was the goal), P(the next place was), and the farthest one's squared distance."""
    from app.core.stopping import STATE_SCALES

    cols = [FEATURES.index(c) for c in STATE_SCALES]
    scale = np.array(list(STATE_SCALES.values()))
    keep = zl["e"] < n
    a = zl["x"][keep][:, cols] / scale
    yl, yn = zl["y"][keep].astype(float), next_labels(zl["y"][keep], zl["e"][keep])
    b = xt[:, cols] / scale
    here, ahead, far = np.empty(len(b)), np.empty(len(b)), np.empty(len(b))
    an, bn = (a * a).sum(1), (b * b).sum(1)
    for s in range(0, len(b), 256):
        d = an[None, :] - 2 * b[s : s + 256] @ a.T + bn[s : s + 256, None]
        idx = np.argpartition(d, k - 1, axis=1)[:, :k]
        here[s : s + 256], ahead[s : s + 256] = yl[idx].mean(1), yn[idx].mean(1)
        far[s : s + 256] = np.take_along_axis(d, idx, 1).max(1)
    return here, ahead, far


def cmd_radius(learn: str, test: str, sizes: list[int]) -> None:
    """The first shipped stop-state rule (fixed scales, 256 nearest, decided only where the farthest of them lies within a
    squared scaled distance R, else the policy's own rule), by learn episodes, for R 0.5 and none."""
    zl, zt = np.load(learn), np.load(test)
    xt, yt, et, dt = zt["x"], zt["y"], zt["e"], zt["d"]
    for n in sizes:
        here, ahead, far = _here_probs(zl, xt, n)
        out = []
        for radius in (0.5, np.inf):
            ok = (far <= radius) & (xt[:, 0] >= 2)
            out.append(f"R {radius}: SR {sr(np.where(ok, here >= ahead, dt.astype(bool)), yt, et):.2f}")
        print(f"{n} episodes: " + "; ".join(out), flush=True)


def cmd_back(learn: str, test: str, n: int, margins: list[float], max_moves: int = 14) -> None:
    """Stop where the shipped rule stops, then go back along the way walked to the earlier place whose state
    the rows rate likeliest to be the goal, where it beats here by `margin` and the way back fits the step
    budget (2t - j <= max_moves). SR exact offline, paired against the shipped rule and the policy's own."""
    zl, zt = np.load(learn), np.load(test)
    xt, yt, et, dt = zt["x"], zt["y"], zt["e"], zt["d"]
    here, ahead, far = _here_probs(zl, xt, n)
    ok = (far <= 0.5) & (xt[:, 0] >= 2)
    shipped = np.where(ok, here >= ahead, dt.astype(bool))
    stops = first_stop(shipped, et)
    starts = {int(et[i]): i for i in range(len(et) - 1, -1, -1)}
    own = yt[first_stop(dt.astype(bool), et)]
    base = yt[stops]
    print(f"{n} learn episodes; own rule SR {100 * own.mean():.2f}, shipped {100 * base.mean():.2f}")
    for margin in margins:
        final, extra = [], []
        for t in stops:
            s = starts[int(et[t])]
            j_best, p_best = t, here[t] + margin
            for j in range(s, t):
                if (t - s) + (t - j) <= max_moves and here[j] > p_best:
                    j_best, p_best = j, here[j]
            final.append(yt[j_best])
            extra.append(t - j_best)
        a = np.array(final)
        m = len(a)
        print(
            f"  margin {margin}: SR {100 * a.mean():.2f}, vs shipped {100 * (a - base).mean():+.2f} ± "
            f"{100 * (a - base).std() / np.sqrt(m):.2f}, vs own {100 * (a - own).mean():+.2f} ± "
            f"{100 * (a - own).std() / np.sqrt(m):.2f}; went back in {100 * np.mean(np.array(extra) > 0):.1f} %"
            f" ({np.mean(extra):.2f} moves back on average)",
            flush=True,
        )


def cmd_horizon(learn: str, test: str, n: int, horizons: list[int], max_moves: int = 14) -> None:
    """Walk `h` moves (or to the walk's end), then go back to the place of the walk the rows rate likeliest to
    be the goal (within the step budget). An upper-bound-like check of how well the rows rank places."""
    zl, zt = np.load(learn), np.load(test)
    xt, yt, et, dt = zt["x"], zt["y"], zt["e"], zt["d"]
    here, _, _ = _here_probs(zl, xt, n)
    own = yt[first_stop(dt.astype(bool), et)]
    for h in horizons:
        final = []
        for ep in np.unique(et):
            rows = np.flatnonzero(et == ep)
            t = min(len(rows) - 1, h)
            cand = [j for j in range(t + 1) if t + (t - j) <= max_moves]
            j = max(cand, key=lambda j: (here[rows[j]], j))
            final.append(yt[rows[j]])
        a = np.array(final)
        print(
            f"  horizon {h}: SR {100 * a.mean():.2f}, vs own {100 * (a - own).mean():+.2f} ± "
            f"{100 * (a - own).std() / np.sqrt(len(a)):.2f}",
            flush=True,
        )


def _paired(a: np.ndarray, b: np.ndarray) -> str:
    n = len(a)
    return (
        f"SR {100 * a.mean():.2f}, paired {100 * (a - b).mean():+.2f} ± {100 * (a - b).std() / np.sqrt(n):.2f} "
        f"({int(((a == 1) & (b == 0)).sum())} gained / {int(((a == 0) & (b == 1)).sum())} lost)"
    )


def cmd_gb(learn: str, test: str, colset: str, n: int, leaves: list[int]) -> None:
    """A learned look-ahead: gradient-boosted trees (scikit-learn) regress 'here was the goal' minus 'the next
    place was' on the learn rows of the first n episodes; stop (from the 2nd move) where the prediction >= 0."""
    zl, zt = np.load(learn), np.load(test)
    keep = zl["e"] < n
    xl, yl, el = zl["x"][keep], zl["y"][keep], zl["e"][keep]
    xt, yt, et, dt = zt["x"], zt["y"], zt["e"], zt["d"]
    cols = list(range(len(FEATURES))) if colset == "all" else [FEATURES.index(c) for c in colset.split("+")]
    own = yt[first_stop(dt.astype(bool), et)]
    for leaf in leaves:
        model = stop_regressor(leaf).fit(xl[:, cols], yl - next_labels(yl, el))
        stop = (model.predict(xt[:, cols]) >= 0.0) & (xt[:, 0] >= 2)
        print(f"{colset} n={n} leaf={leaf}: {_paired(yt[first_stop(stop, et)], own)}", flush=True)


def cmd_scaled(learn: str, test: str, n: int, specs: list[str], k: int = 256) -> None:
    """The shipped look-ahead (k nearest, squared scaled distance) over other states: each spec names
    features and the scale each is divided by, e.g. moves:4+words:12+final_sim:0.15+ahead_final:0.15."""
    zl, zt = np.load(learn), np.load(test)
    keep = zl["e"] < n
    xl, yl, el = zl["x"][keep], zl["y"][keep], zl["e"][keep]
    xt, yt, et, dt = zt["x"], zt["y"], zt["e"], zt["d"]
    yn = next_labels(yl, el)
    own = yt[first_stop(dt.astype(bool), et)]
    for spec in specs:
        parts = [p.split(":") for p in spec.split("+")]
        cols = [FEATURES.index(name) for name, _ in parts]
        scale = np.array([float(s) for _, s in parts])
        a, b = xl[:, cols] / scale, xt[:, cols] / scale
        here, ahead = np.empty(len(b)), np.empty(len(b))
        an, bn = (a * a).sum(1), (b * b).sum(1)
        for s in range(0, len(b), 256):
            d = an[None, :] - 2 * b[s : s + 256] @ a.T + bn[s : s + 256, None]
            idx = np.argpartition(d, k - 1, axis=1)[:, :k]
            here[s : s + 256], ahead[s : s + 256] = yl[idx].mean(1), yn[idx].mean(1)
        stop = (here >= ahead) & (xt[:, 0] >= 2)
        print(f"{spec}: {_paired(yt[first_stop(stop, et)], own)}", flush=True)


def cmd_cost(learn: str, sizes: list[int]) -> None:
    """What the stop model costs: its fit, and one step's estimate, at n judged states (a walk's rows as
    judgments, repeated up to n)."""
    from app.core.lessons import Lesson
    from app.core.stopping import StopModel

    z = np.load(learn)
    x, y, e = z["x"], z["y"], z["e"]
    nxt = next_labels(y, e)
    lessons = [
        Lesson(
            kind="stop_state",
            goal="g",
            step_index=0,
            state={f: float(v) for f, v in zip(FEATURES, row, strict=True)},
            verdict="stop_here" if a else "go_on",
            next_verdict="stop_here" if b else "go_on",
        )
        for row, a, b in zip(x, y, nxt, strict=True)
    ]
    for n in sizes:
        rows = (lessons * (n // len(lessons) + 1))[:n]
        t = time.perf_counter()
        model = StopModel.fit(rows, 1)
        fit = time.perf_counter() - t
        assert model is not None
        took = []
        for ls in rows[:300]:
            t = time.perf_counter()
            model.estimate(ls.state)
            took.append(1000 * (time.perf_counter() - t))
        print(
            f"{n} judgments: fit {fit:.2f} s; estimate p50 {np.median(took):.3f} ms, "
            f"p90 {np.percentile(took, 90):.3f} ms",
            flush=True,
        )


def cmd_past(learn: str, test: str, extras: list[int]) -> None:
    """The trees fitted on learn rows kept only up to where the policy's own rule stopped (as a closed-loop
    fill's judged states are) plus `extra` places past it (what --look-past-stop adds); SR on test."""
    zl, zt = np.load(learn), np.load(test)
    xl, yl, el, dl = zl["x"], zl["y"], zl["e"], zl["d"]
    xt, yt, et, dt = zt["x"], zt["y"], zt["e"], zt["d"]
    target = yl - next_labels(yl, el)
    own = yt[first_stop(dt.astype(bool), et)]
    stops = first_stop(dl.astype(bool), el)
    step = np.zeros(len(el), dtype=int)  # each row's index within its episode
    for i in range(1, len(el)):
        step[i] = step[i - 1] + 1 if el[i] == el[i - 1] else 0
    for extra in extras:
        keep = step <= step[stops][el] + extra
        model = stop_regressor().fit(xl[keep], target[keep])
        stop = (model.predict(xt) >= 0.0) & (xt[:, 0] >= 2)
        print(
            f"rows to the own rule's stop + {extra} ({int(keep.sum())}): {_paired(yt[first_stop(stop, et)], own)}"
        )


def main(argv: list[str]) -> None:
    """Run one subcommand: `argv` is what follows `python -m research.stop_study`."""
    cmd, args = argv[0], argv[1:]
    if cmd == "walk":
        half = args[3] if len(args) > 3 else "all"
        scans = int(args[4]) if len(args) > 4 else 0
        cmd_walk(args[0], int(args[1]), args[2], half, scans)
    elif cmd == "eval":
        cmd_eval(args[0], args[1], args[2:])
    elif cmd == "ahead":
        cmd_ahead(args[0], args[1], args[2], int(args[3]))
    elif cmd == "sizes":
        cmd_sizes(args[0], args[1], args[2], int(args[3]), [int(a) for a in args[4:]])
    elif cmd == "radius":
        cmd_radius(args[0], args[1], [int(a) for a in args[2:]])
    elif cmd == "back":
        cmd_back(args[0], args[1], int(args[2]), [float(a) for a in args[3:]])
    elif cmd == "horizon":
        cmd_horizon(args[0], args[1], int(args[2]), [int(a) for a in args[3:]])
    elif cmd == "gb":
        cmd_gb(args[0], args[1], args[2], int(args[3]), [int(a) for a in args[4:]])
    elif cmd == "scaled":
        cmd_scaled(args[0], args[1], int(args[2]), args[3:])
    elif cmd == "cost":
        cmd_cost(args[0], [int(a) for a in args[1:]])
    elif cmd == "past":
        cmd_past(args[0], args[1], [int(a) for a in args[2:]])
    else:
        raise SystemExit(__doc__)


if __name__ == "__main__":
    main(sys.argv[1:])
