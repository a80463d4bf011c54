"""Experience curation: SQL is the system of record (with history); the Chroma index follows every change.
Everything is of one fleet: the caller's, whose rows (keyed by fleet and id) and indexes (its own collections)
are the only ones a call reads or writes.

The service is its jobs together, one module each: curation (one experience at a time), search, imports (JSON
Lines in and out), index_sync (the outbox and the index writes all of them build on) and reindex (the rebuild
and the consistency check)."""

from __future__ import annotations

from app.services.experiences.curation import Curation
from app.services.experiences.imports import Imports
from app.services.experiences.reindex import Reindex
from app.services.experiences.search import Search


class ExperienceService(Curation, Search, Imports, Reindex):
    """Create, edit, retire, search, export and import experiences; every change leaves a history row."""
