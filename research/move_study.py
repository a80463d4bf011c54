"""Move study: can the numbers the built-in policy itself computes for each listed option (how its text reads
against the sub-goal due, the next one and the final target, direction, visits, distance, the hand-set score and
its rank, progress through the instruction), labelled by the graph (the option nearest the goal is the way),
rank options better than the hand-set score? Such a row holds no caption and no id, so it need not depend on the
building. It asks whether a learnt move model is worth building (docs/self-evolution.md, "What is open").

usage (from the repository root):
    python -m research.move_study walk SPLIT N OUT.npz [HALF SCANS]   # rows: HALF a or b of r2r:train by building
    python -m research.move_study fit LEARN.npz TEST.npz [KINDS N]    # move accuracy, hand-set vs trees (point+gain+pair)
    python -m research.move_study loop LEARN.npz SPLIT N [HALF KIND W] # closed-loop SR, the trees ranking moves
                                                                      # (W > 0: added to the hand-set score × W)

A walk records two kinds of places: every place of the reference path (teacher-forced: the walk follows the path
whatever the policy chose), and every place the policy reached walking on its own (closed loop, never stopping
before its last allowed step), on course or off it. At each, every option's numbers and its graph distance to the
goal. `fit` learns from one walk's rows and scores the other's: move accuracy (the option ranked first is the one
nearest the goal, where one brings the agent closer), on the reference path and off it.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from app.adapters.embedder import SentenceTransformerEmbedder
from app.core.builtin_policy import BuiltinParams, BuiltinPolicy
from app.core.perception import scene_description
from app.core.policy import DecisionContext
from app.core.topological_map import VerbalTopologicalMap
from app.sim.runner import evaluate_episode
from research.stop_study import select, warm

FEATURES = [
    "score",  # the hand-set score
    "gap",  # the best option's hand-set score minus this one's
    "rank",  # 0 for the hand-set best
    "sub_sim",  # how the option's text reads against the sub-goal followed
    "next_sim",  # ... against the next sub-goal (0 at the last)
    "final_sim",  # ... against the instruction's final target
    "prev_sim",  # ... against the previous sub-goal (0 at the first)
    "cos_heading",  # cosine of the option's direction relative to the agent's heading
    "turn_part",  # the hand-set turn term (first move of a sub-goal with a turn word), else 0
    "stairs_part",  # the hand-set stairs term, else 0
    "visits",  # times the agent stood at the option's place
    "distance",  # metres to the option
    "sub_index",  # the sub-goal followed
    "subs",  # sub-goals of the instruction
    "moves",  # moves made
    "options",  # options listed
    "here_sub_sim",  # how this place reads like the sub-goal followed
    "here_final_sim",  # ... like the final target
]


class RecordingPolicy(BuiltinPolicy):
    """The built-in policy that keeps, at each move it decides, every option's numbers (FEATURES) by viewpoint."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.rows: dict[str, list[float]] = {}
        self.ranker: Any = None  # when set, moves go to the option the ranker scores highest

    def _move(self, ctx: Any, view: Any, progress: Any, scored: list[Any], notes: list[str]) -> Any:
        index = {ln.viewpoint_id: i for i, ln in enumerate(view.lines)}
        best = scored[0].score
        n = len(view.subs)
        idx = progress.index
        self.rows = {}
        for rank, s in enumerate(scored):
            vec = view.cand_vecs[index[s.line.viewpoint_id]]
            self.rows[s.line.viewpoint_id] = [
                s.score,
                best - s.score,
                float(rank),
                float(view.sub_vecs[idx] @ vec),
                float(view.sub_vecs[idx + 1] @ vec) if idx + 1 < n else 0.0,
                float(view.sub_vecs[-1] @ vec),
                float(view.sub_vecs[idx - 1] @ vec) if idx > 0 else 0.0,
                math.cos(s.line.relative_heading),
                s.parts.get("turn", 0.0),
                s.parts.get("stairs", 0.0),
                float(ctx.map.visits(s.line.viewpoint_id)),
                float(s.line.distance or 0.0),
                float(idx),
                float(n),
                float(progress.moves),
                float(len(scored)),
                float(view.here_sim[idx]),
                float(view.here_sim[-1]),
            ]
        if self.ranker is not None and len(scored) > 1:
            ids = [s.line.viewpoint_id for s in scored]
            x = np.array([self.rows[v] for v in ids])
            order = np.argsort(-self.ranker(x), kind="stable")
            scored = [scored[i] for i in order]
        return super()._move(ctx, view, progress, scored, notes)


def _context(ep: Any, i: int, obs: Any, vmap: Any, state: dict[str, Any], max_steps: int) -> DecisionContext:
    return DecisionContext(
        step_index=i,
        instruction=ep.instruction,
        landmarks=[],
        observation=obs,
        map=vmap,
        experiences=[],
        policy_state=state,
        max_steps=max_steps,
    )


def walk(
    world: Any, ep: Any, policy: RecordingPolicy, *, teacher: bool, max_steps: int = 15
) -> list[list[float]]:
    """One episode's places (teacher-forced along the reference path, or the policy's own walk): per option, its
    numbers, then [its distance to the goal, the place's distance, on the reference path (1/0), place number]."""
    graph = world.graph(ep.scan)
    goal = ep.path[-1]
    on_path = set(ep.path)
    vmap = VerbalTopologicalMap()
    state: dict[str, Any] = {}
    heading, here = ep.heading, ep.start
    out: list[list[float]] = []
    last = len(ep.path) - 1 if teacher else max_steps - 1
    for i in range(last):
        obs = world.observe(ep.scan, here, heading)
        vmap.observe(obs, scene_description(obs))
        decision = policy.decide_sync(_context(ep, i, obs, vmap, state, max_steps))
        if decision.action.type != "move":
            break
        d_here = graph.distance(here, goal)
        for vp, row in policy.rows.items():
            out.append(row + [graph.distance(vp, goal), d_here, float(here in on_path), float(i)])
        nxt = ep.path[i + 1] if teacher else str(decision.action.viewpoint_id)
        if teacher:
            decision = decision.model_copy(update={"action": decision.action.move(nxt)})
        vmap.record(decision)
        heading = world.heading_after_move(ep.scan, here, nxt)
        here = nxt
    return out


def cmd_walk(split: str, n: int, out: str, half: str = "all", scans: int = 0) -> None:
    import torch

    torch.set_num_threads(1)
    t0 = time.time()
    emb = SentenceTransformerEmbedder()
    world, eps = select(split, n, half, scans)
    warm(world, emb, sorted({e.scan for e in eps}))
    policy = RecordingPolicy(emb, replace(BuiltinParams(), walk_on=True))
    rows: list[list[float]] = []
    for j, ep in enumerate(eps):
        for teacher in (True, False):
            for r in walk(world, ep, policy, teacher=teacher):
                rows.append(r + [float(j), float(teacher)])
        if j % 200 == 0:
            print(f"{j}/{len(eps)} {time.time() - t0:.0f}s", flush=True)
    np.savez(out, rows=np.array(rows))
    print(f"{len(rows)} option rows from {len(eps)} episodes in {time.time() - t0:.0f}s")


def places(rows: np.ndarray) -> list[np.ndarray]:
    """Row indices of each judged place (episode, teacher flag, place number), in order."""
    k = len(FEATURES)
    keys = rows[:, [k + 4, k + 5, k + 3]]
    _, start = np.unique(keys, axis=0, return_index=True)
    bounds = sorted(start) + [len(rows)]
    return [np.arange(a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]


def labels(rows: np.ndarray, group: np.ndarray) -> tuple[int, bool] | None:
    """(the index within the place of the way, the place on the path?) where some option brings the agent
    closer; None where none does (nothing to learn about which way)."""
    k = len(FEATURES)
    d = rows[group, k]
    if not np.isfinite(d).any() or d.min() >= rows[group[0], k + 1] - 1e-6:
        return None
    return int(np.argmin(d)), bool(rows[group[0], k + 2])


def fit_ranker(rows: np.ndarray, n: int | None = None, kind: str = "point", min_leaf: int = 200) -> Any:
    """Gradient-boosted trees (scikit-learn) that score options, fitted on the places with a way:
    `pair`: pairwise, (the way − another option) labelled 1 and its negation 0, an option's score the mean
    logit of winning against the place's others; `point`: a regression of "this option is the way" (0/1);
    `gain`: a regression of the metres the option brings the agent closer, over the most any option there
    does. `point` and `gain` score each option once (a step's cost grows with the options, not their pairs)."""
    from sklearn.ensemble import HistGradientBoostingClassifier, HistGradientBoostingRegressor

    k = len(FEATURES)
    if n is not None:
        rows = rows[rows[:, k + 4] < n]
    xs, ys = [], []
    for g in places(rows):
        lab = labels(rows, g)
        if lab is None:
            continue
        x = rows[g, :k]
        if kind == "pair":
            way = x[lab[0]]
            for i in range(len(g)):
                if i != lab[0]:
                    xs += [way - x[i], x[i] - way]
                    ys += [1.0, 0.0]
        elif kind == "point":
            xs += list(x)
            ys += [float(i == lab[0]) for i in range(len(g))]
        else:
            d = rows[g, k]
            gain = rows[g[0], k + 1] - np.where(np.isfinite(d), d, rows[g[0], k + 1] + 10.0)
            xs += list(x)
            ys += list(gain / max(gain.max(), 1e-6))
    params = {"max_iter": 150, "max_leaf_nodes": 8, "min_samples_leaf": min_leaf, "random_state": 0}
    x_fit, y_fit = np.array(xs), np.array(ys)
    print(f"fitted {kind} on {len(ys)} rows", flush=True)
    if kind == "pair":
        model = HistGradientBoostingClassifier(**params).fit(x_fit, y_fit.astype(int))

        def rank_pairs(x: np.ndarray) -> np.ndarray:
            m = len(x)
            diffs = (x[:, None, :] - x[None, :, :]).reshape(m * m, -1)
            logit = model.decision_function(diffs).reshape(m, m)
            np.fill_diagonal(logit, 0.0)
            return np.asarray(logit.sum(axis=1) / max(m - 1, 1))

        return rank_pairs
    regressor = HistGradientBoostingRegressor(**params).fit(x_fit, y_fit)
    return lambda x: np.asarray(regressor.predict(x))


def cmd_fit(learn: str, test: str, kinds: str = "point+gain+pair", n: str = "0") -> None:
    k = len(FEATURES)
    lr = np.load(learn)["rows"]
    tr = np.load(test)["rows"]
    for kind in kinds.split("+"):
        rank = fit_ranker(lr, int(n) or None, kind)
        counts: dict[str, list[int]] = {}
        for g in places(tr):
            lab = labels(tr, g)
            if lab is None:
                continue
            way, on = lab
            teacher = bool(tr[g[0], k + 5])
            where = "reference path" if teacher else ("own walk, on the path" if on else "own walk, off it")
            hand = int(np.argmin(tr[g, 2]))  # rank 0
            learnt = int(np.argmax(rank(tr[g, :k])))
            c = counts.setdefault(where, [0, 0, 0])
            c[0] += 1
            c[1] += hand == way
            c[2] += learnt == way
        for where, (m, h, lt) in counts.items():
            print(f"{kind} | {where}: {m} places, hand-set {100 * h / m:.1f} %, trees {100 * lt / m:.1f} %")


def cmd_loop(
    learn: str, split: str, n: str, half: str = "all", kind: str = "point", weight: str = "0"
) -> None:
    """Closed-loop SR on SPLIT with the default stop rule, the hand-set ranking vs the trees' (paired); with a
    `weight` w > 0 the trees' score is added, times w, to the hand-set score instead of replacing it."""
    import torch

    torch.set_num_threads(1)
    trees = fit_ranker(np.load(learn)["rows"], None, kind)
    w = float(weight)

    def rank(x: np.ndarray) -> np.ndarray:
        return np.asarray(x[:, 0] + w * trees(x)) if w > 0 else np.asarray(trees(x))

    emb = SentenceTransformerEmbedder()
    world, eps = select(split, int(n), half)
    warm(world, emb, sorted({e.scan for e in eps}))
    srs: dict[str, list[float]] = {"hand-set": [], "trees": []}
    for name, ranker in (("hand-set", None), ("trees", rank)):
        policy = RecordingPolicy(emb, BuiltinParams())
        policy.ranker = ranker
        for ep in eps:
            vmap = VerbalTopologicalMap()
            state: dict[str, Any] = {}
            heading, here = ep.heading, ep.start
            trajectory = [here]
            for i in range(15):
                obs = world.observe(ep.scan, here, heading)
                vmap.observe(obs, scene_description(obs))
                decision = policy.decide_sync(_context(ep, i, obs, vmap, state, 15))
                if decision.action.type != "move":
                    break
                vmap.record(decision)
                nxt = str(decision.action.viewpoint_id)
                heading = world.heading_after_move(ep.scan, here, nxt)
                here = nxt
                trajectory.append(here)
            srs[name].append(evaluate_episode(world, ep, trajectory).sr)
    a, b = np.array(srs["hand-set"]), np.array(srs["trees"])
    diff = b - a
    se = diff.std(ddof=1) / math.sqrt(len(diff)) if len(diff) > 1 else 0.0
    print(
        f"{len(a)} episodes: SR hand-set {100 * a.mean():.2f}, trees {100 * b.mean():.2f} "
        f"({100 * diff.mean():+.2f} ± {100 * se:.2f}; {int((diff > 0).sum())} gained, {int((diff < 0).sum())} lost)"
    )


def main(argv: list[str]) -> None:
    commands: dict[str, Callable[..., None]] = {"walk": cmd_walk, "fit": cmd_fit, "loop": cmd_loop}
    if not argv or argv[0] not in commands:
        print(__doc__)
        raise SystemExit(2)
    args: list[Any] = list(argv[1:])
    if argv[0] == "walk":
        args[1] = int(args[1])
        if len(args) > 4:
            args[4] = int(args[4])
    commands[argv[0]](*args)


if __name__ == "__main__":
    main(sys.argv[1:])
