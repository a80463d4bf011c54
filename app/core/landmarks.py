"""Landmark extraction L = F(I) over a predefined indoor vocabulary V_landmark."""

from __future__ import annotations

import re
from collections.abc import Iterable

ROOMS = [
    "bathroom bedroom kitchen living room dining room family room hallway hall corridor lobby foyer entryway entrance",
    "office study library laundry room closet walk-in closet pantry garage basement attic balcony porch patio deck",
    "terrace veranda courtyard garden yard lounge den nursery playroom gym spa sauna bar wine cellar theater",
    "media room game room billiard room conference room meeting room classroom reception waiting room utility room",
    "mudroom powder room toilet restroom shower room master bedroom guest room sunroom landing stairwell loft",
    "workshop storage room mezzanine atrium gallery",
]

OBJECTS = [
    "bed sofa couch armchair chair stool bench ottoman table dining table coffee table side table desk counter",
    "kitchen counter island kitchen island bar stool cabinet cupboard dresser wardrobe bookshelf bookcase shelf shelves",
    "nightstand refrigerator fridge stove oven microwave dishwasher sink bathtub tub shower toilet mirror vanity towel",
    "lamp chandelier ceiling fan fan fireplace television tv monitor computer piano plant potted plant vase painting",
    "picture photo poster clock rug carpet mat curtain curtains blinds pillow cushion blanket washing machine washer",
    "dryer trash can bin basket box suitcase bicycle treadmill exercise machine pool table ping pong table statue",
    "sculpture fountain pillar column railing banister chest trunk printer speaker radiator heater air conditioner",
    "coat rack hanger umbrella bottle cup plate bowl candle sign exit sign fire extinguisher towel rack soap",
]

STRUCTURES = [
    "door doorway double doors glass door sliding door front door back door archway arch entrance way opening",
    "window windows wall staircase stairs stairway steps step elevator escalator ramp floor ceiling corner",
    "threshold gate fence pool swimming pool hot tub jacuzzi wall painting partition column beam skylight",
    "counter top passage walkway path aisle end top bottom",
]


def _terms(blocks: Iterable[str]) -> list[str]:
    out: list[str] = []
    for block in blocks:
        out.extend(block.split())
    return out


def _phrases() -> list[str]:
    """The vocabulary: single words and the multi-word terms listed explicitly."""
    multi = [
        "living room",
        "dining room",
        "family room",
        "laundry room",
        "walk-in closet",
        "wine cellar",
        "media room",
        "game room",
        "billiard room",
        "conference room",
        "meeting room",
        "waiting room",
        "utility room",
        "powder room",
        "shower room",
        "master bedroom",
        "guest room",
        "storage room",
        "dining table",
        "coffee table",
        "side table",
        "kitchen counter",
        "kitchen island",
        "bar stool",
        "potted plant",
        "ceiling fan",
        "washing machine",
        "trash can",
        "pool table",
        "ping pong table",
        "exercise machine",
        "air conditioner",
        "coat rack",
        "exit sign",
        "fire extinguisher",
        "towel rack",
        "double doors",
        "glass door",
        "sliding door",
        "front door",
        "back door",
        "swimming pool",
        "hot tub",
        "wall painting",
        "counter top",
        "entrance way",
        "end table",
        "glass table",
        "front entrance",
    ]
    singles = [t for t in _terms(ROOMS + OBJECTS + STRUCTURES) if "-" not in t or t == "walk-in"]
    words = {
        "living",
        "dining",
        "family",
        "laundry",
        "walk-in",
        "wine",
        "media",
        "game",
        "billiard",
        "conference",
        "meeting",
        "waiting",
        "utility",
        "powder",
        "master",
        "guest",
        "storage",
        "coffee",
        "side",
        "island",
        "potted",
        "washing",
        "trash",
        "pool",
        "ping",
        "pong",
        "exercise",
        "air",
        "coat",
        "exit",
        "fire",
        "double",
        "glass",
        "sliding",
        "front",
        "back",
        "swimming",
        "hot",
        "counter",
        "end",
        "top",
        "bottom",
        "room",
        "machine",
        "can",
        "rack",
        "sign",
        "cellar",
        "way",
    }
    vocab = list(dict.fromkeys(multi + [w for w in singles if w not in words]))
    return vocab


V_LANDMARK: tuple[str, ...] = tuple(_phrases())

# Plural / variant forms that the simple suffix rules below would miss.
_IRREGULAR = {
    "shelves": "shelf",
    "bookshelves": "bookshelf",
    "knives": "knife",
    "stairs": "stairs",
    "steps": "steps",
    "windows": "window",
    "doors": "door",
    "couches": "couch",
    "benches": "bench",
    "boxes": "box",
    "glasses": "glass door",
    "tv's": "tv",
    "tvs": "tv",
    "staircases": "staircase",
    "stairways": "stairway",
    "hallways": "hallway",
    "bedrooms": "bedroom",
    "bathrooms": "bathroom",
    "curtains": "curtain",
    "blinds": "blinds",
    "cabinets": "cabinet",
    "cupboards": "cupboard",
    "chairs": "chair",
    "tables": "table",
}

_WORD = re.compile(r"[a-z]+(?:[-'][a-z]+)*")


class LandmarkMatcher:
    """Deterministic F(I): longest-match of vocabulary terms, plurals folded, in instruction order."""

    def __init__(self, vocabulary: Iterable[str] = V_LANDMARK) -> None:
        self.vocabulary = tuple(dict.fromkeys(v.lower() for v in vocabulary))
        self._terms = {tuple(v.split()): v for v in self.vocabulary}
        self._max_len = max(len(k) for k in self._terms)

    def normalise(self, term: str) -> str | None:
        """Map a word or phrase (any case, plural) to its vocabulary term, or None."""
        words = tuple(self._singular(w) for w in _WORD.findall(term.lower()))
        if words in self._terms:
            return self._terms[words]
        raw = tuple(_WORD.findall(term.lower()))
        return self._terms.get(raw)

    def _singular(self, word: str) -> str:
        if word in _IRREGULAR:
            return _IRREGULAR[word]
        if (word,) in self._terms:
            return word
        for suffix, repl in (("ies", "y"), ("ches", "ch"), ("shes", "sh"), ("xes", "x"), ("s", "")):
            if word.endswith(suffix) and len(word) > len(suffix) + 2:
                cand = word[: -len(suffix)] + repl
                if (cand,) in self._terms or any(cand in k for k in self._terms):
                    return cand
        return word

    def extract(self, instruction: str) -> list[str]:
        """Landmarks l_1..l_m in the order they first appear in the instruction (duplicates dropped)."""
        words = [self._singular(w) for w in _WORD.findall(instruction.lower())]
        found: list[str] = []
        i = 0
        while i < len(words):
            for n in range(min(self._max_len, len(words) - i), 0, -1):
                term = self._terms.get(tuple(words[i : i + n]))
                if term is not None:
                    if term not in found:
                        found.append(term)
                    i += n
                    break
            else:
                i += 1
        return found
