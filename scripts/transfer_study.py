"""Teacher-forced study of what option judgments carry to buildings never seen, on `r2r:train` split by
building: judgments from the train scans of one half, decisions in the other half, so nothing is tuned on
`val_seen` (which shares train's buildings) or on `val_unseen`.

usage: PYTHONPATH=. python scripts/transfer_study.py N_JUDGE N_DECIDE [name=param:value,param:value ...]
The first N_JUDGE episodes (seeded shuffle, seed 0) of r2r:train whose scan falls in the judging half are walked
along their reference paths and every listed option at every place is judged under the sub-instruction due by
progress, as reflection's judge does for an agent on course (bench/teacher_forced.reference_judgments: +1 the one
nearest the goal when it brings the agent closer, 0 that one when it does not, -1 the others). The first N_DECIDE episodes of the other half are then walked along their reference
paths; at each place every variant adds a vote to every candidate. Variants:
  kind:knn   the product's vote: softmax-weighted verdicts of the k nearest judgments by (goal, option) cosine
             (params w, k, beta, floor)
  kind:words an association table: for every pair (a term of the sub-goal, a landmark term of the option) the
             smoothed log-odds that such an option was the way, less the base rate's, averaged over the pairs
             present (params w, a = smoothing pseudo-count, min = pairs seen fewer times do not vote)
Prints move accuracy (choice == next reference viewpoint) at the first move, later and overall.
"""

from __future__ import annotations

import math
import random
import re
import sys
import time
from collections import Counter
from typing import Any

import numpy as np

from app.core.builtin_policy import BuiltinParams, BuiltinPolicy
from app.core.landmarks import LandmarkMatcher
from app.sim.worlds import open_world
from bench.harness import load_embedder
from bench.teacher_forced import accuracy, compare, judgment_keys, reference_judgments, split_by_building

ACTION_WORDS = frozenset(
    [
        "exit",
        "leave",
        "enter",
        "go",
        "walk",
        "turn",
        "left",
        "right",
        "up",
        "down",
        "past",
        "through",
        "into",
        "out",
        "toward",
        "towards",
        "stop",
        "wait",
        "straight",
        "around",
        "across",
        "pass",
        "continue",
        "follow",
        "take",
        "between",
        "inside",
        "outside",
        "under",
        "behind",
        "front",
        "end",
        "top",
        "bottom",
    ]
)
_WORD = re.compile(r"[a-z]+")
LANDMARKS = LandmarkMatcher()


def goal_terms(goal: str) -> list[str]:
    words = set(_WORD.findall(goal.lower()))
    return ["*"] + sorted(words & ACTION_WORDS) + ["l:" + t for t in LANDMARKS.extract(goal)]


def option_terms(text: str) -> list[str]:
    return ["l:" + t for t in LANDMARKS.extract(text)] or ["l:-"]


n_judge, n_decide = int(sys.argv[1]), int(sys.argv[2])
variants: list[tuple[str, dict[str, Any] | None]] = [("base", None)]
for arg in sys.argv[3:]:
    name, _, kv = arg.partition("=")
    cfg: dict[str, Any] = {}
    for item in (x for x in kv.split(",") if x):
        key, _, value = item.partition(":")
        cfg[key] = value if key == "kind" else float(value)
    variants.append((name, cfg))

t0 = time.time()
world = open_world("r2r:train")
eps = world.episodes("r2r:train")
random.Random(0).shuffle(eps)
judge_half, decide_half = split_by_building(eps)
judge_eps, decide_eps = judge_half[:n_judge], decide_half[:n_decide]
rows = reference_judgments(world, judge_eps)
Y = np.array([r["y"] for r in rows], dtype=float)
base_rate = float((Y > 0).mean())
print(
    f"{len(rows)} judgments from {len(judge_eps)} episodes in {len({e.scan for e in judge_eps})} buildings; "
    f"deciding in {len({e.scan for e in decide_eps})} others; the way {100 * base_rate:.1f}%",
    flush=True,
)

emb = load_embedder()
needs_knn = any(c and c.get("kind", "knn") == "knn" for _, c in variants)
if needs_knn:
    G, T = judgment_keys(emb, rows)

pair_n: Counter[tuple[str, str]] = Counter()
pair_pos: Counter[tuple[str, str]] = Counter()
for r in rows:
    for gt in goal_terms(r["goal"]):
        for ot in option_terms(r["text"]):
            pair_n[(gt, ot)] += 1
            pair_pos[(gt, ot)] += r["y"] > 0
print(
    f"{len(pair_n)} (goal term, option term) pairs; embedded and counted in {time.time() - t0:.0f}s",
    flush=True,
)


def logit(p: float) -> float:
    p = min(max(p, 1e-4), 1 - 1e-4)
    return math.log(p / (1 - p))


class Voting(BuiltinPolicy):
    """The built-in policy with one study variant's vote in place of its lesson vote."""

    def __init__(self, cfg: dict[str, Any] | None) -> None:
        super().__init__(emb, BuiltinParams())
        self.cfg = cfg

    def _lesson_votes(self, ctx, view, progress, scored, notes):  # type: ignore[no-untyped-def]
        c = self.cfg
        if not c or not scored:
            return
        sub = view.subs[progress.index].text
        if c.get("kind", "knn") == "words":
            a, floor = c.get("a", 20.0), c.get("min", 5.0)
            gts = goal_terms(sub)
            for s in scored:
                lifts, weights = [], []
                for gt in gts:
                    for ot in option_terms(s.line.text or s.line.direction):
                        n = pair_n.get((gt, ot), 0)
                        if n < floor:
                            continue
                        rate = (pair_pos[(gt, ot)] + a * base_rate) / (n + a)
                        lifts.append(logit(rate) - logit(base_rate))
                        weights.append(n / (n + a))
                if lifts:
                    vote = c.get("w", 0.1) * float(np.average(lifts, weights=weights))
                    s.parts["lesson"] = vote
                    s.score += vote
            return
        g = self.embedder.embed([sub])[0]
        k = int(c.get("k", 64))
        joint = ((G @ g)[None, :] + view.cand_vecs @ T.T) / 2
        for j, s in enumerate(scored):
            row = joint[j]
            top = np.argpartition(-row, k)[:k]
            w = np.exp(c.get("beta", 20.0) * (row[top] - row[top].max())) * (row[top] >= c.get("floor", 0.5))
            if w.sum() <= 0:
                continue
            vote = c.get("w", 0.5) * float(w @ Y[top] / w.sum())
            s.parts["lesson"] = vote
            s.score += vote


policies = {name: Voting(cfg) for name, cfg in variants}
stats = compare(world, decide_eps, policies)
print(f"{len(decide_eps)} episodes decided in {time.time() - t0:.0f}s")
for name, st in stats.items():
    print(f"{name:>10}: {accuracy(st)}  {dict(variants)[name]}")
