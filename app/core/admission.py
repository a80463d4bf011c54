"""Which new experiences may be retrieved at once, by what their outcome rests on (the poisoning guard).

Reflection records an experience's provenance: whether the server scored the episode against truth it holds (a
task an admin registered), or the outcome is self-reported (metrics a robot sent, or a reference path or graph
it supplied) or a person's verdict, and whether free text from the client (a feedback comment) went into it.
The `verified` policy, the default, lets only server-scored experience without such text land `active`; the
rest lands `quarantined` until an admin approves it (PATCH status). `open` admits everything.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel

from app.core.episode import ReflectionInput
from app.core.experience import ExperienceStatus

AdmissionPolicy = Literal["verified", "open"]
OutcomeSource = Literal["server_scored", "self_reported", "feedback", "none"]


class Provenance(BaseModel):
    """What an experience's outcome rests on (stored as `metadata.provenance`)."""

    outcome: OutcomeSource
    feedback_text: bool = False
    # Whose episode it was: the fleet, and the actor (role:key fingerprint) that started the session.
    fleet: str | None = None
    key: str | None = None
    # Brought in by an admin's import: the outcome is what the file says, not what this server scored.
    imported: bool = False

    @property
    def verified(self) -> bool:
        return self.outcome == "server_scored" and not self.feedback_text and not self.imported


def provenance_of(inputs: ReflectionInput) -> Provenance:
    """The provenance of what reflection writes from these inputs."""
    comment = bool(inputs.feedback is not None and (inputs.feedback.comment or "").strip())
    if inputs.scored and inputs.server_truth:
        return Provenance(outcome="server_scored", feedback_text=comment)
    if inputs.scored:  # scored by the server, but against a path (or a graph) the robot supplied
        return Provenance(outcome="self_reported", feedback_text=comment)
    if inputs.feedback is not None and inputs.feedback.success is not None:
        return Provenance(outcome="feedback", feedback_text=comment)
    if inputs.metrics:
        return Provenance(outcome="self_reported", feedback_text=comment)
    return Provenance(outcome="none", feedback_text=comment)


def admitted_import(
    metadata: dict[str, object], policy: AdmissionPolicy
) -> tuple[dict[str, object], ExperienceStatus]:
    """An imported experience's metadata (its provenance marked `imported`) and the status the policy gives it:
    `verified` quarantines every import, whatever the file says it rests on, until an admin approves it."""
    raw = metadata.get("provenance")
    try:
        provenance = Provenance.model_validate(raw) if isinstance(raw, dict) else Provenance(outcome="none")
    except ValueError:
        provenance = Provenance(outcome="none")
    provenance = provenance.model_copy(update={"imported": True})
    return {**metadata, "provenance": provenance.model_dump()}, admitted_status(provenance, policy)


def admitted_status(provenance: Provenance, policy: AdmissionPolicy) -> ExperienceStatus:
    """`active` when the policy admits experience of this provenance at once, else `quarantined`."""
    if policy == "open" or provenance.verified:
        return "active"
    return "quarantined"
