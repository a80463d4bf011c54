"""Teacher-forced study of (sub-goal, option) judgments: do judgments of options under like-worded sub-goals pick
the right way better than the built-in policy alone? It chose the shipped option vote (`BuiltinParams.w_option`,
`option_shots`, `option_sharpness`, `option_floor`; research/README.md).

usage (from the repository root):
    python -m research.option_study N_TRAIN N_VAL [name=param:value,param:value ...]
The first N_TRAIN episodes of a seeded shuffle (seed 0) of r2r:train are walked along their reference paths; at
each place every listed option is judged against the goal (+1 the one nearest it when it brings the agent
closer, -1 the others), under the sub-instruction due by the route's progress — what reflection's judge writes
for an agent on course. Then the first N_VAL episodes of a seeded shuffle of r2r:val_seen are walked along their
reference paths and each variant adds, to every candidate, the similarity-weighted mean label of its k nearest
judgments by (goal, option) similarity: params w (weight), k, beta (softmax sharpness), gw (goal vs option
weight), pos (vote +1/base instead of ±1), base, pre (judgments kept by goal similarity before the joint
kNN, default 4000; 0 keeps all, as the product's (goal, option) index does), floor (judgments less alike do
not vote). Prints move accuracy (choice == next reference viewpoint) at the first move, later and overall, and
how often it stops at the last reference viewpoint. Minutes of CPU (the train options are embedded once).

The variants replace the policy's lesson vote (`BuiltinPolicy._lesson_votes`, the one hook a study overrides;
research.teacher_forced.STUDY_LESSONS makes it run at every step).
"""

from __future__ import annotations

import random
import sys
import time

import numpy as np

from app.adapters.embedder import SentenceTransformerEmbedder
from app.core.builtin_policy import BuiltinParams, BuiltinPolicy
from app.core.ports import Embedder
from app.sim.worlds import open_world
from research.teacher_forced import accuracy, compare, judgment_keys, reference_judgments


class OptionVotes(BuiltinPolicy):
    """The built-in policy with the (goal, option) kNN vote over judgments (G, T: their goal and option keys,
    Y: their labels) in place of its lesson vote."""

    def __init__(
        self, embedder: Embedder, cfg: dict[str, float] | None, G: np.ndarray, T: np.ndarray, Y: np.ndarray
    ) -> None:
        super().__init__(embedder, BuiltinParams())
        self.cfg, self.G, self.T, self.Y = cfg, G, T, Y
        self.sims: list[float] = []

    def _lesson_votes(self, ctx, view, progress, scored, notes):  # type: ignore[no-untyped-def]
        c = self.cfg
        if not c or not scored:
            return
        G, T, Y = self.G, self.T, self.Y
        g = self.embedder.embed([view.subs[progress.index].text])[0]
        gs = G @ g
        k = int(c.get("k", 32))
        n_pre = int(c.get("pre", 4000))  # the judgments under the closest goals; 0: all (what the index does)
        pre = np.arange(len(gs)) if n_pre <= 0 else np.argpartition(-gs, min(n_pre, len(gs) - 1))[:n_pre]
        gw = c.get("gw", 1.0)
        joint = (gs[pre][None, :] * gw + view.cand_vecs @ T[pre].T) / (1 + gw)
        for j, s in enumerate(scored):
            row = joint[j]
            top = np.argpartition(-row, k)[:k]
            self.sims.append(float(row[top].mean()))
            w = np.exp(c.get("beta", 20.0) * (row[top] - row[top].max())) * (row[top] >= c.get("floor", -1.0))
            if w.sum() <= 0:
                continue
            y = Y[pre][top]
            if c.get("pos", 0):
                y = (y > 0).astype(float) - c.get("base", 0.22)
            vote = c.get("w", 1.0) * float(w @ y / w.sum())
            s.parts["lesson"] = vote
            s.score += vote


def main(argv: list[str]) -> None:
    """`argv`: N_TRAIN N_VAL and the variants, as the usage says."""
    n_train, n_val = int(argv[0]), int(argv[1])
    variants: list[tuple[str, dict[str, float] | None]] = [("base", None)]
    for arg in argv[2:]:
        name, _, kv = arg.partition("=")
        variants.append((name, {k: float(v) for k, v in (x.split(":") for x in kv.split(",") if x)}))

    emb = SentenceTransformerEmbedder()
    t0 = time.time()
    train = open_world("r2r:train")
    train_eps = train.episodes("r2r:train")
    random.Random(0).shuffle(train_eps)
    rows = reference_judgments(train, train_eps[:n_train])
    G, T = judgment_keys(emb, rows)
    Y = np.array([r["y"] for r in rows], dtype=float)
    print(
        f"{len(rows)} option judgments from {n_train} train episodes, embedded in {time.time() - t0:.0f}s",
        flush=True,
    )

    world = open_world("r2r:val_seen")
    eps = world.episodes("r2r:val_seen")
    random.Random(0).shuffle(eps)
    eps = eps[:n_val]
    policies = {name: OptionVotes(emb, cfg, G, T, Y) for name, cfg in variants}
    stats = compare(world, eps, policies)
    print(f"{len(eps)} val_seen episodes in {time.time() - t0:.0f}s")
    for name, st in stats.items():
        print(f"{name:>10}: {accuracy(st)}")
    for name, pol in policies.items():
        if pol.sims:
            q = np.percentile(pol.sims, [10, 50, 90])
            print(
                f"{name:>10}: mean joint similarity of the k nearest judgments p10/p50/p90 {q.round(3).tolist()}"
            )
    print(dict(variants))


if __name__ == "__main__":
    main(sys.argv[1:])
