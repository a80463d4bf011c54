"""Fleets and their API keys: who a bearer token is, and the operator's and fleet admins' key management.

Keys created here are stored as SHA-256 only and shown once. A look-up is remembered for `cache_s` seconds, so a
step costs no SQL query for its key; revoking or rotating a key forgets it in this process at once and in every
other API process within `cache_s`. Bootstrap keys (SEVLN_API_KEYS) live in the environment and never in SQL.
"""

from __future__ import annotations

import hmac
import secrets
import time
import uuid
from collections import OrderedDict
from collections.abc import Mapping

from sqlalchemy.exc import IntegrityError
from sqlalchemy.ext.asyncio import AsyncSession

from app.core.fleet import DEFAULT_FLEET
from app.db.engine import Database
from app.db.models import ApiKeyRow, FleetRow, utcnow
from app.services.errors import Conflict, Forbidden, NotFound
from app.services.fleets import repository as repo
from app.services.fleets.schemas import (
    FleetCreate,
    FleetOut,
    FleetPatch,
    FleetQuotas,
    KeyCreate,
    KeyOut,
    KeySecret,
)
from app.services.principal import Principal, fingerprint, key_hash
from app.settings import Role

CACHE_SIZE = 10_000
KEY_PREFIX = "sevln_"
# Random bytes of a created key: 256 bits, far past the 128 that make guessing hopeless even for an address that
# is never locked out (a valid key keeps working while its address is).
KEY_RANDOM_BYTES = 32


def new_key_secret() -> str:
    """A new key's secret: the prefix and KEY_RANDOM_BYTES from the OS's CSPRNG in base64url (43 characters)."""
    return KEY_PREFIX + secrets.token_urlsafe(KEY_RANDOM_BYTES)


def _fleet_out(row: FleetRow) -> FleetOut:
    return FleetOut(
        id=row.id,
        name=row.name,
        admission=row.admission,  # type: ignore[arg-type]
        quotas=FleetQuotas.model_validate(row.quotas) if row.quotas else None,
        created_by=row.created_by,
        created_at=row.created_at,
    )


def _key_out(row: ApiKeyRow) -> KeyOut:
    return KeyOut.model_validate(row, from_attributes=True)


def _principal(role: str, key_id: str, fleet: str) -> Principal:
    return Principal(role=role, key_id=key_id, fleet=fleet, operator=role == "operator")  # type: ignore[arg-type]


class FleetService:
    """Authenticates bearer tokens and manages fleets and keys (operators: all; a fleet's admin: its own)."""

    def __init__(
        self, *, db: Database, bootstrap: Mapping[str, tuple[Role, str]], cache_s: float = 5.0
    ) -> None:
        self.db = db
        self.bootstrap = dict(bootstrap)
        self.cache_s = cache_s
        self._cache: OrderedDict[str, tuple[float, Principal | None, str | None]] = OrderedDict()

    # -- who is calling -------------------------------------------------------------------------------------
    async def authenticate(self, token: str) -> Principal | None:
        """The principal of a bootstrap or API-created key, or None for an unknown or revoked one."""
        for key, (role, fleet) in self.bootstrap.items():
            if hmac.compare_digest(key.encode(), token.encode()):
                return _principal(role, fingerprint(key), fleet)
        digest = key_hash(token)
        now = time.monotonic()
        cached = self._cache.get(digest)
        if cached is not None and now - cached[0] < self.cache_s:
            return cached[1]
        async with self.db() as db:
            row = await repo.key_by_hash(db, digest)
        principal = None if row is None else _principal(row.role, row.fingerprint, row.fleet_id)
        self._remember(digest, principal, None if row is None else row.id)
        return principal

    def _remember(self, digest: str, principal: Principal | None, key_id: str | None) -> None:
        self._cache[digest] = (time.monotonic(), principal, key_id)
        self._cache.move_to_end(digest)
        while len(self._cache) > CACHE_SIZE:
            self._cache.popitem(last=False)

    def _forget(self, key_id: str) -> None:
        for digest in [d for d, (_, _, kid) in self._cache.items() if kid == key_id]:
            del self._cache[digest]

    async def ensure_bootstrap_fleets(self) -> None:
        """Every fleet a bootstrap key names exists in SQL (so its admin can create keys in it)."""
        wanted = {DEFAULT_FLEET} | {fleet for _, fleet in self.bootstrap.values()}
        for fleet_id in sorted(wanted):  # one transaction each: processes starting together may race on one
            try:
                async with self.db.begin() as db:
                    if await repo.get_fleet(db, fleet_id) is None:
                        db.add(FleetRow(id=fleet_id, name=fleet_id, created_by="bootstrap"))
            except IntegrityError:
                continue  # another process created it between our read and our insert

    # -- fleets ---------------------------------------------------------------------------------------------
    @staticmethod
    def _may_manage(principal: Principal, fleet_id: str) -> None:
        if principal.operator or (principal.is_admin and principal.fleet == fleet_id):
            return
        raise Forbidden("Only an operator, or this fleet's admin, may manage its keys.")

    async def create_fleet(self, body: FleetCreate, principal: Principal) -> FleetOut:
        if not principal.operator:
            raise Forbidden("Only an operator may create fleets.")
        row = FleetRow(
            id=body.id,
            name=body.name or body.id,
            admission=body.admission,
            created_by=principal.actor,
            created_at=utcnow(),
        )
        try:
            async with self.db.begin() as db:
                if await repo.get_fleet(db, body.id) is not None:
                    raise Conflict(f"Fleet '{body.id}' exists already.")
                db.add(row)
        except IntegrityError as exc:
            raise Conflict(f"Fleet '{body.id}' exists already.") from exc
        return _fleet_out(row)

    async def list_fleets(self, principal: Principal) -> list[FleetOut]:
        """Every fleet for an operator; its own for a fleet admin."""
        if not (principal.operator or principal.is_admin):
            raise Forbidden("Only an operator or a fleet's admin may list fleets.")
        async with self.db() as db:
            rows = await repo.fleets(db, None if principal.operator else principal.fleet)
        return [_fleet_out(r) for r in rows]

    async def get_fleet(self, fleet_id: str, principal: Principal) -> FleetOut:
        self._may_manage(principal, fleet_id)
        async with self.db() as db:
            row = await repo.get_fleet(db, fleet_id)
        if row is None:
            raise NotFound(f"Unknown fleet '{fleet_id}'.")
        return _fleet_out(row)

    async def patch_fleet(self, fleet_id: str, body: FleetPatch, principal: Principal) -> FleetOut:
        """Rename a fleet or set its admission policy (an operator, or the fleet's admin); its quotas (an operator
        only: a fleet's admin raising its own would make them no bound)."""
        self._may_manage(principal, fleet_id)
        if "quotas" in body.model_fields_set and not principal.operator:
            raise Forbidden("Only an operator may set a fleet's quotas.")
        async with self.db.begin() as db:
            row = await repo.get_fleet(db, fleet_id)
            if row is None:
                raise NotFound(f"Unknown fleet '{fleet_id}'.")
            if body.name is not None:
                row.name = body.name
            if "admission" in body.model_fields_set:
                row.admission = body.admission
            if "quotas" in body.model_fields_set:
                set_quotas = body.quotas.model_dump(exclude_none=True) if body.quotas is not None else {}
                row.quotas = set_quotas or None
            out = _fleet_out(row)
        return out

    async def admission(self, fleet_id: str) -> str | None:
        """The fleet's own admission policy (None: the server's)."""
        async with self.db() as db:
            row = await repo.get_fleet(db, fleet_id)
        return None if row is None else row.admission

    # -- keys -----------------------------------------------------------------------------------------------
    async def create_key(self, fleet_id: str, body: KeyCreate, principal: Principal) -> KeySecret:
        self._may_manage(principal, fleet_id)
        if body.role == "operator" and not principal.operator:
            raise Forbidden("Only an operator may create operator keys.")
        secret = new_key_secret()
        row = ApiKeyRow(
            id=f"key_{uuid.uuid4().hex[:20]}",
            fleet_id=fleet_id,
            role=body.role,
            label=body.label,
            key_hash=key_hash(secret),
            fingerprint=fingerprint(secret),
            created_by=principal.actor,
            created_at=utcnow(),
        )
        async with self.db.begin() as db:
            if await repo.get_fleet(db, fleet_id) is None:
                raise NotFound(f"Unknown fleet '{fleet_id}'.")
            db.add(row)
        self._cache.pop(row.key_hash, None)
        return KeySecret(**_key_out(row).model_dump(), key=secret)

    async def list_keys(self, fleet_id: str, principal: Principal) -> list[KeyOut]:
        self._may_manage(principal, fleet_id)
        async with self.db() as db:
            if await repo.get_fleet(db, fleet_id) is None:
                raise NotFound(f"Unknown fleet '{fleet_id}'.")
            return [_key_out(r) for r in await repo.keys(db, fleet_id)]

    async def rotate_key(self, fleet_id: str, key_id: str, principal: Principal) -> KeySecret:
        """A new secret for the same key id and role; the old secret stops working."""
        self._may_manage(principal, fleet_id)
        secret = new_key_secret()
        async with self.db.begin() as db:
            row = await self._live_key(db, fleet_id, key_id, principal)
            row.key_hash = key_hash(secret)
            row.fingerprint = fingerprint(secret)
            row.rotated_at = utcnow()
            out = _key_out(row)
        self._forget(key_id)
        return KeySecret(**out.model_dump(), key=secret)

    async def revoke_key(self, fleet_id: str, key_id: str, principal: Principal) -> KeyOut:
        self._may_manage(principal, fleet_id)
        async with self.db.begin() as db:
            row = await self._live_key(db, fleet_id, key_id, principal)
            row.revoked_at = utcnow()
            out = _key_out(row)
        self._forget(key_id)
        return out

    @staticmethod
    async def _live_key(db: AsyncSession, fleet_id: str, key_id: str, principal: Principal) -> ApiKeyRow:
        row = await repo.key(db, fleet_id, key_id)
        if row is None or row.revoked_at is not None:
            raise NotFound(f"Unknown or revoked key '{key_id}' in fleet '{fleet_id}'.")
        if row.role == "operator" and not principal.operator:
            raise Forbidden("Only an operator may change operator keys.")
        return row
