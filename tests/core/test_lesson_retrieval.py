"""Lessons in the store: indexed per kind by their goal, replaced with their experience, never from a quarantined
one, found for the sub-instructions of a new instruction, and filtered by the session's exclusion."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.adapters.chroma_index import ChromaExperienceIndex, make_client
from app.adapters.chroma_lessons import ChromaLessonIndex
from app.adapters.memory_index import InMemoryExperienceIndex
from app.adapters.memory_lessons import InMemoryLessonIndex
from app.core import retrieval
from app.core.episode import Exclusion
from app.core.experience import Experience
from app.core.lessons import Lesson
from app.core.retrieval import ExperienceRetriever, SessionOptionJudgments, SessionStopStates
from app.core.stopping import StopModel
from tests import factories as make


def _move(goal: str, right: str, wrong: str = "") -> Lesson:
    return Lesson(
        kind="move", goal=goal, step_index=0, right_text=right, right_direction="front", wrong_text=wrong
    )


def _stop(goal: str, place: str, verdict: str = "stop_here") -> Lesson:
    return Lesson(kind="stop", goal=goal, step_index=3, place=place, verdict=verdict)  # type: ignore[arg-type]


def _experiences() -> list[Any]:
    return [
        make.experience(
            "exp_bath",
            ["bathroom"],
            environment_id="scanA",
            metadata={"path_id": "7"},
            lessons=[
                _move("Exit the bathroom", "a hallway with a door", "a bathroom with a sink"),
                _stop("the bedroom door", "a bedroom with a bed"),
            ],
        ),
        make.experience(
            "exp_stairs",
            ["stairs"],
            environment_id="scanB",
            lessons=[_move("Walk up the stairs", "a staircase with a railing")],
        ),
    ]


@pytest.fixture(params=["memory", "chroma", "chroma-resident"])
def retriever(request: pytest.FixtureRequest, embedder: Any, tmp_path: Path) -> ExperienceRetriever:
    """Each lesson index; `chroma-resident` warmed as a serving process warms it, so that its option judgments
    are searched in the process and every write after goes to that copy too."""
    if request.param == "memory":
        return ExperienceRetriever(
            embedder, InMemoryExperienceIndex(), InMemoryLessonIndex(embedder.dimension)
        )
    client = make_client(path=tmp_path / "chroma")
    dims = {"model_name": embedder.model_name, "dimension": embedder.dimension}
    lessons = ChromaLessonIndex(client, **dims)
    if request.param == "chroma-resident":
        assert lessons.warm("option") == 0 and lessons._resident is not None and lessons._resident.ready
    return ExperienceRetriever(embedder, ChromaExperienceIndex(client, **dims), lessons)


def test_lessons_are_found_by_goal_and_kind(retriever: ExperienceRetriever) -> None:
    retriever.add(_experiences())
    assert retriever.lessons is not None and retriever.lessons.count() == 3
    (leave, climb) = retriever.lessons_for(["Leave the bathroom", "Go up the staircase"], "move", 1)
    assert leave[0].lesson.right_text == "a hallway with a door" and leave[0].experience_id == "exp_bath"
    assert (leave[0].environment_id, leave[0].path_id) == ("scanA", "7")
    assert climb[0].lesson.goal == "Walk up the stairs" and climb[0].similarity > leave[0].similarity - 0.5
    (stop,) = retriever.lessons_for(["the door of the bedroom"], "stop", 5)
    assert [h.lesson.place for h in stop] == [
        "a bedroom with a bed"
    ]  # stop lessons never answer move queries


def test_replacing_an_experience_replaces_its_lessons_and_quarantine_removes_them(
    retriever: ExperienceRetriever,
) -> None:
    bath, stairs = _experiences()
    retriever.add([bath, stairs])
    retriever.add([bath.model_copy(update={"lessons": [_move("Exit the bathroom", "a corridor")]})])
    hits = retriever.lessons_for(["Exit the bathroom"], "move", 5)[0]
    assert sorted(h.lesson.right_text for h in hits) == ["a corridor", "a staircase with a railing"]
    assert retriever.lessons_for(["the bedroom door"], "stop", 5) == [[]]
    retriever.add([stairs.model_copy(update={"status": "quarantined"})])
    assert [h.experience_id for h in retriever.lessons_for(["Walk up the stairs"], "move", 5)[0]] == [
        "exp_bath"
    ]
    assert retriever.lessons is not None
    retriever.lessons.delete(["exp_bath"])
    retriever.forget_lessons()
    assert retriever.lessons_for(["Exit the bathroom"], "move", 5) == [[]]


def test_a_fresh_write_adds_without_looking_for_old_lessons_and_a_repeat_keeps_one_copy(
    retriever: ExperienceRetriever,
) -> None:
    bath, stairs = _experiences()
    retriever.add([bath, stairs], fresh=True)
    assert retriever.lessons is not None and retriever.lessons.count() == 3
    retriever.add([bath], fresh=True)  # a retried reflection write: the same ids, kept once
    assert retriever.lessons.count() == 3
    # A fresh write does not remove: a caller that passes it for an experience already indexed otherwise
    # would leave the old lessons behind, which is why only a just-created experience is written fresh.
    retriever.add(
        [bath.model_copy(update={"lessons": [_move("Exit the bathroom", "a corridor")]})], fresh=True
    )
    assert retriever.lessons.count() == 4
    retriever.add([bath.model_copy(update={"lessons": [_move("Exit the bathroom", "a corridor")]})])
    assert retriever.lessons.count() == 2


def test_an_exclusion_drops_lessons_of_that_building_or_path_before_the_cut(
    retriever: ExperienceRetriever,
) -> None:
    retriever.add(_experiences())
    same_scan = Exclusion(environment_id="scanA")
    other_path = Exclusion(environment_id="scanA", path_id="8")
    same_path = Exclusion(environment_id="scanA", path_id="7")
    goal = ["Exit the bathroom"]
    assert [h.experience_id for h in retriever.lessons_for(goal, "move", 1, same_scan)[0]] == ["exp_stairs"]
    assert [h.experience_id for h in retriever.lessons_for(goal, "move", 1, other_path)[0]] == ["exp_bath"]
    assert [h.experience_id for h in retriever.lessons_for(goal, "move", 1, same_path)[0]] == ["exp_stairs"]
    hits = retriever.retrieve_sync(["bathroom"], "Exit the bathroom", 2, same_scan)
    assert [e.id for e, _ in hits] == ["exp_stairs"]  # the experiences themselves likewise


def test_remembered_lesson_queries_are_forgotten_when_the_store_changes(
    retriever: ExperienceRetriever,
) -> None:
    bath, _ = _experiences()
    assert retriever.lessons_for(["Exit the bathroom"], "move", 3) == [[]]
    retriever.add([bath])  # through the retriever: the remembered empty answer is dropped
    assert len(retriever.lessons_for(["Exit the bathroom"], "move", 3)[0]) == 1


def test_the_index_keeps_a_compact_view_and_no_lessons_in_the_experience_record() -> None:
    exp = make.experience(
        scenes=[make.scene(0, "vp0", "a hallway\nleft: a door\nright: a window")],
        decisions=[make.decision_record(0, "vp0", "vp1", thinking="long reasoning " * 40)],
        lessons=[_move("Walk down the hall", "a hallway")],
    )
    view = exp.retrieval_view()
    assert view.scenes[0].description == "a hallway" and view.decisions[0].thinking == ""
    assert view.lessons == [] and view.decisions[0].action == exp.decisions[0].action
    assert len(view.model_dump_json()) < len(exp.model_dump_json()) / 2


def test_new_lessons_forget_only_the_remembered_queries_they_would_enter(
    retriever: ExperienceRetriever, embedder: Any
) -> None:
    bath, stairs = _experiences()
    retriever.add([bath, stairs])
    calls: list[str] = []
    assert retriever.lessons is not None
    real_query = retriever.lessons.query

    def counting(vectors: Any, k: int, kind: Any) -> Any:
        calls.append(kind)
        return real_query(vectors, k, kind)

    retriever.lessons.query = counting  # type: ignore[method-assign]
    retriever.lessons_for(["Exit the bathroom"], "move", 1)  # full: its floor is the best lesson's
    retriever.lessons_for(["the bedroom door"], "stop", 5)  # fewer than asked: any stop lesson enters it
    assert calls == ["move", "stop"]
    far = make.experience(
        "exp_far", ["garage"], lessons=[_move("Open the garage gate", "a driveway with a car")]
    )
    vectors = retriever.lesson_vectors([far])
    retriever.write([far], retriever.vectors([far]), vectors, forget=False)
    retriever.forget_lessons_beaten([far], vectors)
    retriever.lessons_for(["Exit the bathroom"], "move", 1)
    retriever.lessons_for(["the bedroom door"], "stop", 5)
    assert calls == ["move", "stop"]  # a move lesson far from both goals: both answers still stand
    near = make.experience(
        "exp_near",
        ["bathroom"],
        lessons=[_move("Exit the bathroom", "a landing"), _stop("the garage", "a garage")],
    )
    vectors = retriever.lesson_vectors([near])
    retriever.write([near], retriever.vectors([near]), vectors, forget=False)
    retriever.forget_lessons_beaten([near], vectors)
    hits = retriever.lessons_for(["Exit the bathroom"], "move", 1)[0]
    stops = retriever.lessons_for(["the bedroom door"], "stop", 5)[0]
    assert calls == [
        "move",
        "stop",
        "move",
        "stop",
    ]  # both asked again, and the answers include the new lessons
    assert hits[0].experience_id in {"exp_bath", "exp_near"} and len(stops) == 2


def _option(goal: str, option: str, verdict: str) -> Lesson:
    return Lesson(kind="option", goal=goal, step_index=0, option_text=option, verdict=verdict)  # type: ignore[arg-type]


def _judged() -> list[Any]:
    return [
        make.experience(
            "exp_hall",
            ["hallway"],
            environment_id="scanA",
            metadata={"path_id": "7"},
            lessons=[
                _option("Exit the bathroom", "a hallway with a door", "the_way"),
                _option("Exit the bathroom", "a bathtub and a sink", "not_the_way"),
                _option("Walk up the stairs", "a bathtub and a sink", "the_way"),  # same option, another goal
            ],
        ),
        make.experience(
            "exp_kitchen",
            ["kitchen"],
            environment_id="scanB",
            lessons=[_option("Exit the bathroom", "a kitchen with an island", "not_the_way")],
        ),
    ]


def test_option_judgments_are_found_by_the_pair_of_goal_and_option(
    retriever: ExperienceRetriever, embedder: Any
) -> None:
    retriever.add(_judged())
    assert retriever.lessons is not None and retriever.lessons.count() == 4
    goal = embedder.embed(["Leave the bathroom"])[0]
    options = embedder.embed(["a corridor with a door", "a sink and a bathtub"])
    corridor, sink = retriever.option_judgments(goal, options, 1)
    assert (corridor[0].lesson.option_text, corridor[0].lesson.verdict) == (
        "a hallway with a door",
        "the_way",
    )
    # the same option under a goal like this one, not the one judged under "Walk up the stairs"
    assert (sink[0].lesson.goal, sink[0].lesson.verdict) == ("Exit the bathroom", "not_the_way")
    assert sink[0].similarity > 0.7 and (sink[0].environment_id, sink[0].path_id) == ("scanA", "7")
    # option judgments never answer goal-keyed lesson queries, and are keyed twice as wide
    assert retriever.lessons_for(["Exit the bathroom"], "move", 5) == [[]]
    assert retriever.lessons_for(["Exit the bathroom"], "stop", 5) == [[]]


def test_option_judgments_obey_the_exclusion_and_leave_with_their_experience(
    retriever: ExperienceRetriever, embedder: Any
) -> None:
    hall, kitchen = _judged()
    retriever.add([hall, kitchen])
    goal = embedder.embed(["Exit the bathroom"])[0]
    option = embedder.embed(["a hallway with a door"])
    (hits,) = retriever.option_judgments(goal, option, 1, Exclusion(environment_id="scanA"))
    assert [h.experience_id for h in hits] == ["exp_kitchen"]  # the best allowed, not the best of all
    retriever.add([hall.model_copy(update={"status": "quarantined"})])
    assert [h.experience_id for h in retriever.option_judgments(goal, option, 5)[0]] == ["exp_kitchen"]


def test_a_session_whose_store_fails_decides_without_option_judgments(embedder: Any) -> None:
    class Broken(InMemoryLessonIndex):
        def query(self, vectors: Any, k: int, kind: Any) -> Any:
            raise ConnectionError("the store is down")

    judge = SessionOptionJudgments(
        ExperienceRetriever(embedder, InMemoryExperienceIndex(), Broken(embedder.dimension))
    )
    options = embedder.embed(["a door", "a window"])
    assert judge.near(embedder.embed(["Exit"])[0], options, 8) == [[], []]


def test_an_index_that_fetched_a_lesson_sees_it_change_when_another_process_rewrites_it(
    embedder: Any, tmp_path: Path
) -> None:
    """The Chroma lesson index keeps the lessons it fetched by record id; a record's id names its content, so a
    rewrite made through another index on the same store (another API process) is never answered stale."""
    client = make_client(path=tmp_path / "chroma")
    dims = {"model_name": embedder.model_name, "dimension": embedder.dimension}
    api_a = ExperienceRetriever(
        embedder, ChromaExperienceIndex(client, **dims), ChromaLessonIndex(client, **dims)
    )
    api_b = ExperienceRetriever(
        embedder, ChromaExperienceIndex(client, **dims), ChromaLessonIndex(client, **dims)
    )
    hall, _ = _judged()
    api_a.add([hall])
    goal = embedder.embed(["Exit the bathroom"])[0]
    option = embedder.embed(["a hallway with a door"])
    assert api_a.option_judgments(goal, option, 1)[0][0].lesson.verdict == "the_way"  # fetched once, kept
    flipped = [
        lesson.model_copy(update={"verdict": "not_the_way"}) if lesson.verdict == "the_way" else lesson
        for lesson in hall.lessons
    ]
    api_b.add([hall.model_copy(update={"lessons": flipped, "version": hall.version + 1})])
    (hits,) = api_a.option_judgments(goal, option, 1)
    assert (hits[0].lesson.option_text, hits[0].lesson.verdict) == ("a hallway with a door", "not_the_way")
    assert api_a.option_judgments(goal, option, 1)[0][0].lesson.verdict == "not_the_way"


def _state_judgment(moves: float, verdict: str, next_verdict: str | None = None) -> Lesson:
    return Lesson(
        kind="stop_state",
        goal="the red door",
        step_index=int(moves),
        state={"moves": moves, "words": 20.0, "final_sim": 0.4},
        verdict=verdict,  # type: ignore[arg-type]
        next_verdict=next_verdict,  # type: ignore[arg-type]
    )


def _judging(exp_id: str, scan: str, n: int, verdict: str, next_verdict: str) -> Experience:
    """An experience of n judgments of one state (5 moves in): the place was / was not the destination."""
    return make.experience(
        exp_id,
        ["door"],
        environment_id=scan,
        lessons=[_state_judgment(5.0, verdict, next_verdict)] * n,
    )


def test_the_stop_model_learns_only_from_the_judgments_the_exclusion_allows(
    retriever: ExperienceRetriever,
) -> None:
    if isinstance(retriever.lessons, ChromaLessonIndex):
        retriever.lessons._batch = 70  # lessons_of pages through the collection
    retriever.add(
        [
            _judging("exp_a", "scanA", 300, "stop_here", "go_on"),
            _judging("exp_b", "scanB", 300, "go_on", "stop_here"),
        ]
    )
    assert retriever.lessons is not None and len(retriever.lessons.lessons_of("stop_state")) == 600
    here = {"moves": 5.0, "words": 20.0, "final_sim": 0.4}
    both = retriever.stop_model(None, 250)
    assert (
        both is not None and both.rows == 600 and both.estimate(here).advantage == pytest.approx(0, abs=1e-6)
    )
    only_b = retriever.stop_model(Exclusion(environment_id="scanA"), 250)
    assert only_b is not None and only_b.rows == 300 and not only_b.estimate(here).stop
    only_a = retriever.stop_model(Exclusion(environment_id="scanB"), 250)
    assert only_a is not None and only_a.estimate(here).stop
    assert retriever.stop_model(Exclusion(environment_id="scanB"), 301) is None  # too few allowed
    # excluding a path leaves out its whole building: one model per building, still leakage-free
    per_path = retriever.stop_model(Exclusion(environment_id="scanB", path_id="elsewhere"), 250)
    assert per_path is only_a
    # a state-keyed judgment answers no goal-keyed query
    assert retriever.lessons_for(["the red door"], "stop", 5) == [[]]


def test_the_stop_model_is_kept_until_the_judgments_change_by_a_quarter(
    retriever: ExperienceRetriever, monkeypatch: pytest.MonkeyPatch
) -> None:
    retriever.add([_judging("exp_a", "scanA", 400, "stop_here", "go_on")])
    first = retriever.stop_model(None, 250)
    assert first is not None and retriever.stop_model(None, 250) is first
    retriever.add([_judging("exp_b", "scanB", 60, "go_on", "stop_here")])  # 15 % more: kept
    assert retriever.stop_model(None, 250) is first
    retriever.add([_judging("exp_c", "scanC", 100, "go_on", "stop_here")])  # 40 % more: refitted
    assert retriever.stop_model(None, 250) is first  # the step is not kept waiting for the refit
    refitted = _next_model(retriever, first)
    assert refitted is not None and refitted.rows == 560
    # a quarantine takes effect once the model is STOP_MODEL_TTL_S old
    c = _judging("exp_c", "scanC", 100, "go_on", "stop_here")
    retriever.add([c.model_copy(update={"status": "quarantined", "version": c.version + 1})])
    assert retriever.stop_model(None, 250) is refitted
    monkeypatch.setattr(retrieval, "STOP_MODEL_TTL_S", 0.0)
    latest = _next_model(retriever, refitted)
    assert latest is not None and latest.rows == 460


def _next_model(retriever: ExperienceRetriever, current: object) -> StopModel | None:
    """The model a background refit puts in place of `current` (asked for as steps would)."""
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        model = retriever.stop_model(None, 250)
        if model is not current:
            return model
        time.sleep(0.05)
    raise AssertionError("the stop model was not refitted in 30 s")


def test_the_stop_state_count_is_asked_again_only_after_a_change_or_once_it_is_old(
    embedder: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A step asks for the stop model at almost every step; the index is asked for the judgments' count only
    after a change through this retriever, or once the last count is STOP_COUNT_TTL_S old (another process's
    writes)."""

    class Counting(InMemoryLessonIndex):
        counts = 0

        def kind_count(self, kind: Any) -> int:
            self.counts += kind == "stop_state"
            return super().kind_count(kind)

    index = Counting(embedder.dimension)
    retriever = ExperienceRetriever(embedder, InMemoryExperienceIndex(), index)
    retriever.add([_judging("exp_a", "scanA", 400, "stop_here", "go_on")])
    first = retriever.stop_model(None, 250)
    assert first is not None and all(retriever.stop_model(None, 250) is first for _ in range(5))
    assert index.counts == 1  # six steps, one count
    # a change through this retriever is seen at once
    retriever.add([_judging("exp_b", "scanB", 200, "go_on", "stop_here")])
    assert retriever.stop_model(None, 250) is first and index.counts == 2
    refitted = _next_model(retriever, first)
    assert refitted is not None and refitted.rows == 600
    elsewhere = _judging("exp_c", "scanC", 400, "go_on", "stop_here")  # written by another process
    index.upsert([elsewhere], retriever.lesson_vectors([elsewhere]), fresh=True)
    counted = index.counts
    assert retriever.stop_model(None, 250) is refitted and index.counts == counted  # the count is still young
    monkeypatch.setattr(retrieval, "STOP_COUNT_TTL_S", 0.0)
    latest = _next_model(retriever, refitted)
    assert latest is not None and latest.rows == 1000 and index.counts > counted


def test_a_failed_refit_keeps_the_model_in_use(embedder: Any) -> None:
    class Flaky(InMemoryLessonIndex):
        fail = False

        def lessons_of(self, kind: Any) -> Any:
            if self.fail:
                raise ConnectionError("the store is down")
            return super().lessons_of(kind)

    index = Flaky(embedder.dimension)
    retriever = ExperienceRetriever(embedder, InMemoryExperienceIndex(), index)
    retriever.add([_judging("exp_a", "scanA", 400, "stop_here", "go_on")])
    first = retriever.stop_model(None, 250)
    index.fail = True
    retriever.add([_judging("exp_b", "scanB", 300, "go_on", "stop_here")])
    for _ in range(20):  # refits fail in the background; steps keep the model they had
        assert retriever.stop_model(None, 250) is first
        time.sleep(0.02)
    index.fail = False
    assert _next_model(retriever, first) is not None


def test_a_session_whose_store_fails_stops_by_the_policy_own_rule(embedder: Any) -> None:
    class Broken(InMemoryLessonIndex):
        def kind_count(self, kind: Any) -> int:
            raise ConnectionError("the store is down")

    judge = SessionStopStates(
        ExperienceRetriever(embedder, InMemoryExperienceIndex(), Broken(embedder.dimension))
    )
    assert judge.model(8) is None


def test_move_lessons_come_back_with_their_look_vectors_and_other_kinds_without(
    retriever: ExperienceRetriever, embedder: Any
) -> None:
    """Both indexes keep a move lesson's right and wrong way embedded beside its key (what the policy compares
    candidates with), as the embedder gives them; stop lessons keep none."""
    retriever.add(_experiences())
    (hits,) = retriever.lessons_for(["Exit the bathroom"], "move", 1)
    assert hits[0].looks is not None
    assert hits[0].looks == pytest.approx(
        embedder.embed(["a hallway with a door", "a bathroom with a sink"]), abs=1e-6
    )
    (stop,) = retriever.lessons_for(["the bedroom door"], "stop", 1)
    assert stop[0].looks is None


def test_an_index_refuses_a_lesson_vector_of_the_wrong_width(
    retriever: ExperienceRetriever, embedder: Any
) -> None:
    """A move lesson's vector is its key alone or its key and two looks; any other width is a caller's mistake,
    refused with what was expected rather than stored cut into the wrong pieces."""
    bath, _ = _experiences()
    assert retriever.lessons is not None
    vectors = retriever.lesson_vectors([bath])
    key_only = [[vectors[0][0][: embedder.dimension], vectors[0][1]]]
    retriever.lessons.upsert([bath], key_only)  # no looks: allowed, the hit comes back without them
    (hits,) = retriever.lessons_for(["Exit the bathroom"], "move", 1)
    assert hits[0].lesson.right_text == "a hallway with a door" and hits[0].looks is None
    wrong = [[vectors[0][0][: 2 * embedder.dimension], vectors[0][1]]]
    with pytest.raises(
        ValueError, match=f"its key has {embedder.dimension}, its key and looks {3 * embedder.dimension}"
    ):
        retriever.lessons.upsert([bath], wrong)


def test_an_experience_stop_state_judgments_are_kept_together_and_read_whole(
    retriever: ExperienceRetriever,
) -> None:
    """No step searches the stop-state judgments by vector (the stop model reads them all), so an experience's
    judgments share records, 16 at most a record: one Chroma record for a reflection's eight instead of eight.
    Counts, reads, the reindex check and removal see every judgment; a vector search of them is refused."""
    from app.adapters.lesson_records import STOP_STATES_PER_RECORD

    judged = [_state_judgment(float(m), "go_on", "stop_here") for m in range(STOP_STATES_PER_RECORD + 4)]
    exp = make.experience(
        "exp_judged",
        ["door"],
        environment_id="scanA",
        metadata={"path_id": "7"},
        lessons=[*judged, _stop("the red door", "a hall with a red door")],
    )
    retriever.add([exp, _judging("exp_other", "scanB", 3, "stop_here", "go_on")], fresh=True)
    index = retriever.lessons
    assert index is not None
    assert index.kind_count("stop_state") == len(judged) + 3 and index.count() == len(judged) + 4
    if isinstance(index, ChromaLessonIndex):  # 20 judgments in two records, 3 in one
        stored = index._collections["stop_state"].get(include=["documents", "metadatas"])
        assert len(stored["ids"]) == 3 and stored["documents"] == [None, None, None]  # no full-text index
        assert sorted(int(m["lessons"]) for m in stored["metadatas"]) == [3, 4, 16]
    mine = sorted(
        (h.lesson for h in index.lessons_of("stop_state") if h.experience_id == "exp_judged"),
        key=lambda lesson: lesson.step_index,
    )
    assert mine == judged  # the whole judgments, in order, with where they came from
    hit = next(h for h in index.lessons_of("stop_state") if h.experience_id == "exp_judged")
    assert (hit.environment_id, hit.path_id, hit.similarity) == ("scanA", "7", 0.0)
    assert index.entries()["exp_judged"] == (len(judged) + 1, exp.version)
    with pytest.raises(ValueError, match="read whole"):
        index.query(np.zeros((1, 3), dtype=np.float32), 5, "stop_state")
    index.delete(["exp_judged"])
    assert index.kind_count("stop_state") == 3 and index.count() == 3
    retriever.add([exp])  # written again (not fresh): still one copy
    retriever.add([exp])
    assert index.kind_count("stop_state") == len(judged) + 3


def test_stop_state_judgments_written_one_a_record_are_still_read(embedder: Any, tmp_path: Path) -> None:
    """A store written before judgments were kept together holds one judgment a record, its document the
    lesson's JSON and no lesson count: it is read, counted and checked as before, with no reindex needed."""
    client = make_client(path=tmp_path / "chroma")
    index = ChromaLessonIndex(client, model_name=embedder.model_name, dimension=embedder.dimension)
    old = [_state_judgment(float(m), "stop_here", "go_on") for m in range(3)]
    index._collections["stop_state"].add(
        ids=[f"exp_old:{i}:digest{i}" for i in range(3)],
        embeddings=np.zeros((3, 3), dtype=np.float32),
        documents=[lesson.model_dump_json() for lesson in old],
        metadatas=[{"experience_id": "exp_old", "version": 2, "trust": 1.0} for _ in range(3)],
    )
    assert index.kind_count("stop_state") == 3 and index.count() == 3
    assert sorted((h.lesson for h in index.lessons_of("stop_state")), key=lambda x: x.step_index) == old
    assert index.entries() == {"exp_old": (3, 2)}


def test_a_lesson_record_carries_no_empty_field_and_reads_back_the_same_lesson() -> None:
    from app.adapters.lesson_records import hit_of, lesson_body

    for lesson in [
        _move("Exit the bathroom", "a hallway with a door"),
        _stop("the bedroom door", "a bedroom with a bed", "go_on"),
        _state_judgment(3.0, "go_on", "stop_here"),
        Lesson(kind="option", goal="turn left", step_index=1, option_text="a door", verdict="not_the_way"),
    ]:
        document = lesson_body(lesson)
        assert '""' not in document and "null" not in document and "{}" not in document
        assert len(document) < len(lesson.model_dump_json())
        assert hit_of(document, {"experience_id": "e"}, 0.5).lesson == lesson


class _CountedGets:
    """A Chroma collection that counts the record fetches (`get`) made through it."""

    def __init__(self, inner: Any) -> None:
        self.inner, self.gets = inner, 0

    def __getattr__(self, name: str) -> Any:
        if name == "get":
            self.gets += 1
        return getattr(self.inner, name)


def _chroma_retriever(embedder: Any, path: Path) -> ExperienceRetriever:
    client = make_client(path=path)
    dims = {"model_name": embedder.model_name, "dimension": embedder.dimension}
    return ExperienceRetriever(
        embedder, ChromaExperienceIndex(client, **dims), ChromaLessonIndex(client, **dims)
    )


def test_warmed_option_judgments_are_answered_without_fetching_their_records(
    embedder: Any, tmp_path: Path
) -> None:
    """What the service does when it opens a store: the option judgments are kept fetched (in pages), and a
    step's query then asks Chroma for ids and distances only, with the same answer as a cold index gives."""
    cold = _chroma_retriever(embedder, tmp_path / "chroma")
    cold.add(_judged())
    goal = embedder.embed(["Leave the bathroom"])[0]
    options = embedder.embed(["a corridor with a door", "a sink and a bathtub"])
    want = cold.option_judgments(goal, options, 2)
    warm = _chroma_retriever(embedder, tmp_path / "chroma")  # another process opening the same store
    index = warm.lessons
    assert isinstance(index, ChromaLessonIndex)
    index._batch = 1  # one record a page
    assert index.warm("option") == 4
    counted = index._collections["option"] = _CountedGets(index._collections["option"])  # type: ignore[assignment]
    got = warm.option_judgments(goal, options, 2)
    assert counted.gets == 0
    assert [[(h.lesson, h.experience_id) for h in hits] for hits in got] == [
        [(h.lesson, h.experience_id) for h in hits] for hits in want
    ]
    assert [h.similarity for h in got[0]] == pytest.approx([h.similarity for h in want[0]], abs=1e-6)
    with pytest.raises(ValueError, match="read whole"):
        index.warm("stop_state")


def test_a_searched_lesson_written_with_its_json_as_document_is_still_found(
    embedder: Any, tmp_path: Path
) -> None:
    """Records from before the lesson JSON moved into the metadata keep it in their document: a query fetches
    it from there, as a warm-up does."""
    retriever = _chroma_retriever(embedder, tmp_path / "chroma")
    index = retriever.lessons
    assert isinstance(index, ChromaLessonIndex)
    lesson = _move("Exit the bathroom", "a hallway with a door")
    index._collections["move"].add(
        ids=["exp_old:0:digest"],
        embeddings=embedder.embed([lesson.goal]),
        documents=[lesson.model_dump_json()],
        metadatas=[{"experience_id": "exp_old", "version": 1, "trust": 1.0}],
    )
    (hits,) = retriever.lessons_for(["Exit the bathroom"], "move", 1)
    assert hits[0].lesson == lesson and hits[0].experience_id == "exp_old"
    fresh = ChromaLessonIndex(index.client, model_name=embedder.model_name, dimension=embedder.dimension)
    assert fresh.warm("move") == 1 and fresh._fetched["exp_old:0:digest"].lesson == lesson


def test_the_service_keeps_a_store_option_judgments_fetched_in_the_background(
    embedder: Any, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """app.bootstrap.warm_in_background: the option judgments end up copied into the process without the caller
    waiting for them; a store that fails meanwhile is logged, and steps ask Chroma as they go."""
    import threading

    from app.bootstrap import warm_in_background

    retriever = _chroma_retriever(embedder, tmp_path / "chroma")
    retriever.add(_judged())
    index = retriever.lessons
    assert isinstance(index, ChromaLessonIndex) and index._resident is None
    warm_in_background(index)
    deadline = time.monotonic() + 20
    while not (index._resident and index._resident.ready) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert index._resident is not None and index._resident.ready and len(index._resident) == 4

    class Failing(ChromaLessonIndex):
        def warm(self, kind: Any = "option", limit: int = 0) -> int:
            raise ConnectionError("the store is down")

    broken = Failing(index.client, model_name=embedder.model_name, dimension=embedder.dimension)
    warm_in_background(broken)
    for thread in threading.enumerate():
        if thread.name == "sevln-warm-options":
            thread.join(timeout=20)
    assert "copying the option judgments into the process failed" in caplog.text
