from app.core.instruction import split_instruction
from app.core.landmarks import V_LANDMARK, LandmarkMatcher


def test_vocabulary_is_large_and_has_multiword_terms():
    assert len(V_LANDMARK) >= 150
    assert {"dining table", "living room", "washing machine", "staircase"} <= set(V_LANDMARK)


def test_matcher_folds_plurals_prefers_longest_match_and_keeps_order():
    m = LandmarkMatcher()
    got = m.extract(
        "Walk past the sofas into the living room, then stop by the dining tables near the windows."
    )
    assert got == ["sofa", "living room", "dining table", "window"]
    assert m.extract("Go past the bookshelves and the benches") == ["bookshelf", "bench"]
    assert m.extract("nothing to see") == []


def test_normalise_maps_to_vocabulary_or_none():
    m = LandmarkMatcher()
    assert m.normalise("Dining Tables") == "dining table"
    assert m.normalise("spaceship") is None


def test_split_instruction_directions_and_stop():
    subs = split_instruction(
        "Go up the stairs and turn right, then enter the bedroom on your left and stop by the bed."
    )
    assert [s.text for s in subs] == [
        "Go up the stairs",
        "turn right and enter the bedroom on your left",
        "stop by the bed",
    ]
    assert subs[0].vertical == "up"
    assert subs[1].turn == 90.0
    assert subs[2].stop and subs[2].target_text == "bed"


def test_split_instruction_turn_words():
    assert split_instruction("Turn around and exit the room.")[0].turn == 180.0
    assert split_instruction("Veer left past the table.")[0].turn == -45.0
    assert split_instruction("Walk straight down the hallway.")[0].turn == 0.0
    assert split_instruction("")[0].stop
