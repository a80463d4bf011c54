"""Experiences in and out as JSON Lines: the export, read in batches, and the streaming import, applied batch by
batch as the body arrives (docs/service.md, "Importing")."""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator, Sequence
from dataclasses import dataclass

import numpy as np
from pydantic import ValidationError
from sqlalchemy.ext.asyncio import AsyncSession

from app.core.admission import AdmissionPolicy, admitted_import
from app.core.experience import Experience
from app.db.models import ExperienceHistoryRow, ExperienceRow, utcnow
from app.services.errors import Invalid, PayloadTooLarge, QuotaExceeded, Unavailable, validation_sentence
from app.services.experiences import repository as repo
from app.services.experiences.index_sync import Embedded, IndexSync
from app.services.experiences.rows import body_of, fill_row, history_values, row_values
from app.services.experiences.schemas import ExperienceImport, ImportResult
from app.services.paging import encode_cursor
from app.services.principal import Principal

EXPORT_BATCH = 500
VALIDATE_PIECE = 32  # import lines validated per call (pydantic holds the GIL too)


class Imports(IndexSync):
    """Export a fleet's experiences, and import a JSON Lines body into it."""

    async def export(self, principal: Principal, **filters: str | None) -> AsyncIterator[bytes]:
        """JSON Lines of every matching experience of the caller's fleet, oldest first, read in batches."""
        cursor: str | None = None
        while True:
            async with self.db() as db:
                rows = await repo.page(
                    db, fleet=principal.fleet, limit=EXPORT_BATCH, cursor=cursor, **filters
                )
            if not rows:
                return
            yield "".join(json.dumps(r.body, ensure_ascii=False) + "\n" for r in rows).encode()
            if len(rows) < EXPORT_BATCH:
                return
            cursor = encode_cursor(rows[-1].created_at, rows[-1].id)

    async def import_stream(
        self, chunks: AsyncIterator[bytes], principal: Principal, limits: ImportLimits
    ) -> ImportResult:
        """Apply a JSON Lines body as it arrives, batch by batch (docs/service.md, "Importing"): create unknown
        ids, update those whose incoming version is newer, skip the rest. Every line before a bad one is
        applied and the import stops there; a body past `limits.max_bytes` stops with 413."""
        result = ImportResult(created=0, updated=0, skipped=0)
        reader = LineReader(limits.max_line_bytes)
        seen: set[str] = set()
        pending: list[tuple[int, bytes]] = []
        received = 0

        async def apply(batch: list[tuple[int, bytes]]) -> None:
            exps, error = await self._validate(batch, seen)
            await self._import_batch(exps, principal, limits, result)
            if error is not None:
                raise Invalid(f"{error} {_applied(result)} Fix that line and send the file again.")
            if limits.pause_s > 0:
                await asyncio.sleep(limits.pause_s)

        async for chunk in chunks:
            received += len(chunk)
            if received > limits.max_bytes:
                raise PayloadTooLarge(
                    f"The import body is larger than {limits.max_bytes} bytes (SEVLN_MAX_IMPORT_BYTES). "
                    f"{_applied(result, stopped=True)} Send the rest in another request."
                )
            lines, too_long = reader.feed(chunk)
            pending.extend(lines)
            while len(pending) >= limits.batch or (too_long is not None and pending):
                batch, pending = pending[: limits.batch], pending[limits.batch :]
                await apply(batch)
            if too_long is not None:
                raise Invalid(
                    f"Line {too_long} is longer than {limits.max_line_bytes} bytes. {_applied(result)} "
                    "Fix that line and send the file again."
                )
        pending.extend(reader.close())
        while pending:
            batch, pending = pending[: limits.batch], pending[limits.batch :]
            await apply(batch)
        return result

    async def _validate(
        self, lines: Sequence[tuple[int, bytes]], seen: set[str]
    ) -> tuple[list[Experience], str | None]:
        """`_validate_lines` in pieces of VALIDATE_PIECE from the bulk lane, stopping at the first bad line."""
        exps: list[Experience] = []
        for start in range(0, len(lines), VALIDATE_PIECE):
            piece, error = await self._lane.run(_validate_lines, lines[start : start + VALIDATE_PIECE], seen)
            exps.extend(piece)
            if error is not None:
                return exps, error
        return exps, None

    async def _import_batch(
        self, incoming: Sequence[Experience], principal: Principal, limits: ImportLimits, result: ImportResult
    ) -> None:
        """One batch of an import: decide from a read, embed and index off the write lock, then one short
        write transaction that re-checks each id (a concurrent edit wins over a stale line)."""
        if not incoming:
            return
        fleet = principal.fleet
        async with self.db() as db:
            known = await repo.versions(db, fleet, [e.id for e in incoming])
        todo = [e for e in incoming if e.id not in known or e.version > known[e.id]]
        if not limits.keep_status:  # the fleet's admission decides, not the status the file gives
            todo = [_admitted(e, limits.admission) for e in todo]
        result.skipped += len(incoming) - len(todo)
        if not todo:
            return
        if self.quotas is not None:
            new = sum(1 for e in todo if e.id not in known)
            if new and await self.quotas.room(fleet, "experiences") < new:
                raise QuotaExceeded(
                    f"This batch would take fleet '{fleet}' past its experience quota "
                    f"(SEVLN_QUOTA_EXPERIENCES, or the fleet's own). {_applied(result, stopped=True)}"
                )
        embedded = await self._embed_in_chunks(todo, limits.embed_chunk)
        written: list[Experience] = []
        creates: list[Experience] = []
        async with self.db.begin() as db:
            existing = await repo.get_many(db, fleet, [e.id for e in todo])
            for exp in todo:
                row = existing.get(exp.id)
                if row is None:
                    creates.append(exp)
                elif exp.version > row.version:
                    self._replace(db, row, exp, actor=principal.actor, keep_status=limits.keep_status)
                else:
                    continue
                written.append(exp)
            await repo.insert_many(
                db,
                [row_values(e, fleet) for e in creates],
                [history_values(e, principal.actor, fleet, keep_status=limits.keep_status) for e in creates],
            )
            await self.mark(db, [e.id for e in written], fleet=fleet)
        result.created += len(creates)
        result.updated += len(written) - len(creates)
        result.skipped += len(todo) - len(written)
        try:
            await self.sync_index(
                [e.id for e in written],
                fleet=fleet,
                written=written,
                embedded=embedded,
                strict=True,
                bulk=True,
            )
        except Unavailable as exc:
            raise Unavailable(
                f"{exc.detail.rstrip('.')}. {_applied(result, stopped=True)} They are saved; the index catches "
                "up with them at the next start or write, and sending the file again finishes the import."
            ) from exc

    async def _embed_in_chunks(self, exps: Sequence[Experience], chunk: int) -> Embedded:
        """Vectors for these experiences, `chunk` at a time, in the embedder's bulk process (nice 19): the kernel
        serves the robots' embedding processes first, and each call is small."""
        pieces = [await self.embed(exps[i : i + chunk], bulk=True) for i in range(0, len(exps), chunk)]
        return Embedded(
            list(exps),
            np.concatenate([p.keys for p in pieces]),
            [v for p in pieces for v in p.lessons],
        )

    def _replace(
        self, db: AsyncSession, row: ExperienceRow, exp: Experience, *, actor: str, keep_status: bool
    ) -> None:
        before = dict(row.body)
        fill_row(row, exp)
        after = body_of(exp)
        db.add(
            ExperienceHistoryRow(
                fleet_id=row.fleet_id,
                experience_id=exp.id,
                version=exp.version,
                action="imported",
                actor=actor,
                at=utcnow(),
                changes={
                    **{
                        k: {"from": before.get(k), "to": after[k]} for k in after if before.get(k) != after[k]
                    },
                    "import": {"keep_status": keep_status},
                },
                snapshot=after,
            )
        )


def _admitted(exp: Experience, policy: AdmissionPolicy) -> Experience:
    metadata, status = admitted_import(dict(exp.metadata), policy)
    return exp.model_copy(update={"metadata": metadata, "status": status})


@dataclass(frozen=True)
class ImportLimits:
    """How an import reads and writes: the most bytes in a body and in one line, lines per SQL transaction,
    texts per embedding call, and a pause between batches (yields to robots)."""

    max_bytes: int
    max_line_bytes: int
    batch: int = 256
    embed_chunk: int = 32
    pause_s: float = 0.0
    # keep_status (an admin's ?keep_status=true): the file's status and provenance stand; else the fleet's
    # `admission` decides each line's status and its provenance is marked imported
    keep_status: bool = False
    admission: AdmissionPolicy = "verified"


class LineReader:
    """Splits a byte stream into numbered lines as it arrives (blank lines are counted and dropped), holding at
    most one unfinished line, of at most `max_line_bytes`."""

    def __init__(self, max_line_bytes: int) -> None:
        self.max_line_bytes = max_line_bytes
        self._rest = bytearray()
        self._number = 0

    def feed(self, chunk: bytes) -> tuple[list[tuple[int, bytes]], int | None]:
        """The lines this chunk completes, and the number of a line found longer than the limit (the lines
        returned are those before it; nothing after it is read)."""
        self._rest += chunk
        out: list[tuple[int, bytes]] = []
        start = 0
        while (end := self._rest.find(b"\n", start)) >= 0:
            if end - start > self.max_line_bytes:
                return out, self._number + 1
            self._number += 1
            line = bytes(self._rest[start:end])
            if line.strip():
                out.append((self._number, line))
            start = end + 1
        del self._rest[:start]
        if len(self._rest) > self.max_line_bytes:
            return out, self._number + 1
        return out, None

    def close(self) -> list[tuple[int, bytes]]:
        """The last line, when the body does not end with a newline."""
        rest, self._rest = bytes(self._rest), bytearray()
        if not rest.strip():
            return []
        self._number += 1
        return [(self._number, rest)]


def _validate_lines(
    lines: Sequence[tuple[int, bytes]], seen: set[str]
) -> tuple[list[Experience], str | None]:
    """The experiences of these lines, validated with the public schema, up to the first bad line, and what is
    wrong with that line (None when every line is good). Blocking: run it in a thread."""
    out: list[Experience] = []
    for number, raw in lines:
        try:
            body = ExperienceImport.model_validate_json(raw)
        except ValidationError as exc:
            return out, f"Line {number}: {_line_problem(exc)}"
        if body.id in seen:
            return out, f"Line {number}: experience {body.id} appears twice in the file."
        now = utcnow()
        exp = Experience.model_validate(
            {
                **body.model_dump(exclude={"created_at", "updated_at"}),
                "created_at": body.created_at or now,
                "updated_at": body.updated_at or body.created_at or now,
            }
        )
        seen.add(exp.id)
        out.append(exp)
    return out, None


def _line_problem(exc: ValidationError) -> str:
    errors = list(exc.errors())
    if errors and errors[0].get("type") in ("json_invalid", "json_type", "model_type"):
        return "not a JSON object."
    if errors and not errors[0].get("loc"):  # a rule over the whole line, not one field
        return str(errors[0].get("msg", "is not valid")).removeprefix("Value error, ").rstrip(".") + "."
    return validation_sentence(errors)


def _applied(result: ImportResult, *, stopped: bool = False) -> str:
    done = result.created + result.updated + result.skipped
    where = "before the import stopped" if stopped else "before it"
    return (
        f"The {done} line{'' if done == 1 else 's'} {where} {'was' if done == 1 else 'were'} applied "
        f"(created {result.created}, "
        f"updated {result.updated}, skipped {result.skipped})."
    )
