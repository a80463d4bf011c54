"""Fleets partition everything the service stores; these names are shared by the core, adapters and SQL."""

from __future__ import annotations

import re

# The fleet of a bootstrap key written without `@fleet`, and of every row that predates fleets.
DEFAULT_FLEET = "default"
# A fleet id: lower-case letters, digits and inner dashes, at most 24; it names Chroma collections.
FLEET_ID_PATTERN = r"^[a-z0-9](?:[a-z0-9-]{0,22}[a-z0-9])?$"


def valid_fleet_id(value: str) -> bool:
    return re.fullmatch(FLEET_ID_PATTERN, value) is not None
