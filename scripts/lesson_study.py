"""Teacher-forced lesson study: a store's lessons against decisions along the reference path.

usage: PYTHONPATH=. python scripts/lesson_study.py LESSONS SPLIT N [name=param:value,param:value ...]
LESSONS is a fill's experiences.jsonl (or a lessons*.jsonl of {lesson, experience_id, environment_id} rows);
the first N episodes of SPLIT (e.g. r2r:val_seen) in a seeded shuffle (seed 0) are walked along their reference path, and
for each BuiltinParams variant it prints move accuracy (choice == next reference viewpoint) at the first move
and later, early stops, and how often it stops at the last reference viewpoint. Slow: minutes per 25 episodes.
"""

from __future__ import annotations

import random
import sys
import time
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np

from app.core.builtin_policy import BuiltinParams, BuiltinPolicy
from app.core.instruction import split_instruction
from app.core.policy import LessonContext
from app.core.ports import LessonHit
from app.sim.worlds import open_world
from bench.harness import load_embedder, read_experiences
from bench.teacher_forced import reference_walk, tally

fill, split, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
variants = [("base", {})]
for arg in sys.argv[4:]:
    name, _, kv = arg.partition("=")
    variants.append((name, {k: float(v) for k, v in (x.split(":") for x in kv.split(",") if x)}))

emb = load_embedder()
move_l, stop_l = [], []
if "lessons" in Path(fill).name:
    import json

    from app.core.lessons import Lesson

    for line in Path(fill).read_text(encoding="utf-8").splitlines():
        r = json.loads(line)
        les = Lesson.model_validate(r["lesson"])
        (move_l if les.kind == "move" else stop_l).append((les, r["experience_id"], r["environment_id"]))
else:
    for e in read_experiences(Path(fill)):
        for les in e.lessons:
            hit = (les, e.id, e.environment_id)
            (move_l if les.kind == "move" else stop_l).append(hit)
print(f"{len(move_l)} move lessons, {len(stop_l)} stop lessons", flush=True)
t0 = time.time()
cache = Path(fill + ".goals.npz")
if cache.exists():
    z = np.load(cache)
    move_vecs, stop_vecs = z["move"], z["stop"]
else:
    move_vecs = emb.embed([le.goal for le, _, _ in move_l])
    stop_vecs = emb.embed([le.goal for le, _, _ in stop_l])
    np.savez(cache, move=move_vecs, stop=stop_vecs)
print(f"embedded goals in {time.time() - t0:.0f}s", flush=True)


def knn(vecs, pool, queries, k):
    q = emb.embed(queries)
    sims = q @ vecs.T
    out = []
    for row in sims:
        top = np.argpartition(-row, k)[:k]
        top = top[np.argsort(-row[top])]
        out.append([LessonHit(pool[j][0], float(row[j]), pool[j][1], pool[j][2]) for j in top])
    return out


world = open_world(split)
eps = world.episodes(split)
random.Random(0).shuffle(eps)
eps = eps[:n]
policies = {name: BuiltinPolicy(emb, replace(BuiltinParams(), **kv)) for name, kv in variants}
stats: dict[str, Counter[str]] = {name: Counter() for name in policies}


def report():
    for name, st in stats.items():
        if not st["n0"]:
            continue
        print(
            f"{name:>14}: step0 {100 * st['m0'] / st['n0']:.1f}  later {100 * st['m1'] / max(st['n1'], 1):.1f}  "
            f"all {100 * (st['m0'] + st['m1']) / (st['n0'] + st['n1']):.1f}  early-stop {st['early']}  "
            f"stop-at-goal {100 * st['stop'] / max(st['nstop'], 1):.1f}  n={st['n0'] + st['n1']}",
            flush=True,
        )


for e_i, ep in enumerate(eps):
    if e_i and e_i % 25 == 0:
        print(f"-- {e_i} episodes, {time.time() - t0:.0f}s", flush=True)
        report()
    subs = split_instruction(ep.instruction)
    lessons = LessonContext(
        move=knn(move_vecs, move_l, [s.text for s in subs], 48),
        stop=knn(stop_vecs, stop_l, [subs[-1].target_text], 48)[0],
    )
    for name, pol in policies.items():
        tally(stats[name], reference_walk(world, ep, pol, lessons))
print(f"{len(eps)} episodes of {split} in {time.time() - t0:.0f}s")
report()
print(dict(variants))
