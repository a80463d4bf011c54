"""Teacher-forced study: does the built-in policy's own experience of its scores carry to buildings never
seen? A judgment keyed by what the policy computed for an option (its score parts, its margin to the best, its
rank, the step, the direction) instead of by captions cannot depend on the building.

usage: PYTHONPATH=. python scripts/feature_study.py N_LEARN N_DECIDE
`r2r:train` split by building (bench/teacher_forced.split_by_building, seeded shuffle, seed 0): the policy walks the
first N_LEARN episodes of one half along their reference paths, and every listed option becomes a row (its
features; 1 when it is the next reference viewpoint). In the first N_DECIDE episodes of the other half each
variant adds w x (P(the way | features) - the base rate) to every candidate, P from the 64 nearest rows
(standardised features) or from a logistic regression. Prints move accuracy as the other lesson studies do.
"""

from __future__ import annotations

import random
import sys
import time
from collections.abc import Callable

import numpy as np
from sklearn.linear_model import LogisticRegression
from sklearn.neighbors import KNeighborsClassifier
from sklearn.preprocessing import StandardScaler

from app.core.builtin_policy import BuiltinParams, BuiltinPolicy
from app.sim.worlds import open_world
from bench.harness import load_embedder
from bench.teacher_forced import STUDY_LESSONS, accuracy, compare, reference_walk, split_by_building

PARTS = ("text", "next", "turn", "forward", "stairs", "revisit")
DIRECTIONS = ("front", "left", "right", "behind")


def features(ctx, view, progress, scored) -> np.ndarray:  # type: ignore[no-untyped-def]
    """One row per candidate: its score parts, its score's and text's margin to the best, its rank, how many
    options, first step or not, how far through the instruction, its direction."""
    scores = np.array([s.score for s in scored])
    texts = np.array([s.parts.get("text", 0.0) for s in scored])
    rows = []
    for j, s in enumerate(scored):
        row = [s.parts.get(p, 0.0) for p in PARTS]
        row += [s.score - scores.max(), texts[j] - texts.max(), float((scores > s.score).sum()), len(scored)]
        row += [float(ctx.step_index == 0), progress.index / max(len(view.subs) - 1, 1)]
        row += [float(s.line.direction == d) for d in DIRECTIONS]
        rows.append(row)
    return np.array(rows)


class Scoring(BuiltinPolicy):
    """The built-in policy that records each step's candidate features and, given a model, votes with it."""

    def __init__(self, embedder, model: Callable[[np.ndarray], np.ndarray] | None = None, w: float = 0.0):  # type: ignore[no-untyped-def]
        super().__init__(embedder, BuiltinParams())
        self.model, self.w = model, w
        self.last: tuple[list[str], np.ndarray] = ([], np.zeros((0, 0)))

    def _lesson_votes(self, ctx, view, progress, scored, notes):  # type: ignore[no-untyped-def]
        rows = features(ctx, view, progress, scored)
        self.last = ([s.line.viewpoint_id for s in scored], rows)
        if self.model is not None:
            for s, p in zip(scored, self.model(rows), strict=True):
                s.parts["lesson"] = self.w * float(p)
                s.score += self.w * float(p)


n_learn, n_decide = int(sys.argv[1]), int(sys.argv[2])
t0 = time.time()
emb = load_embedder()
world = open_world("r2r:train")
eps = world.episodes("r2r:train")
random.Random(0).shuffle(eps)
learn, decide = split_by_building(eps)
learn, decide = learn[:n_learn], decide[:n_decide]
recorder = Scoring(emb)
X: list[np.ndarray] = []
Y: list[float] = []
for ep in learn:
    for _, _, nxt in reference_walk(world, ep, recorder, STUDY_LESSONS):
        if nxt is not None:
            ids, rows = recorder.last
            X.append(rows)
            Y += [float(v == nxt) for v in ids]
x, y = np.vstack(X), np.array(Y)
base = float(y.mean())
print(f"{len(x)} option rows from {len(learn)} episodes, the way {100 * base:.1f}%, {time.time() - t0:.0f}s")
scale = StandardScaler().fit(x)
knn = KNeighborsClassifier(64).fit(scale.transform(x), y)
logit = LogisticRegression(max_iter=2000).fit(scale.transform(x), y)
policies: dict[str, Scoring] = {"base": Scoring(emb)}
for w in (0.5, 1.0, 2.0):
    policies[f"knn w={w}"] = Scoring(emb, lambda r: knn.predict_proba(scale.transform(r))[:, 1] - base, w)
    policies[f"logit w={w}"] = Scoring(emb, lambda r: logit.predict_proba(scale.transform(r))[:, 1] - base, w)
stats = compare(world, decide, policies)
print(f"{len(decide)} episodes of other buildings decided in {time.time() - t0:.0f}s")
for name, st in stats.items():
    print(f"{name:>12}: {accuracy(st)}")
