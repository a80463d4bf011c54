"""`sevln` command line: serve, worker, reindex, export-openapi (sub-commands hang off one typer app)."""

from __future__ import annotations

import asyncio
import json
import math
from pathlib import Path
from typing import Annotated, Any

import typer

from app.settings import Settings, is_loopback

cli = typer.Typer(
    help="SE-VLN: a training-free, self-evolving vision-language navigation agent.",
    no_args_is_help=True,
    add_completion=False,
)
OPENAPI_PATH = Path("openapi/openapi.json")


def load_settings(**overrides: Any) -> Settings:
    """The settings from the environment; one refused is a sentence on stderr and exit code 2 (no traceback,
    and never the refused value: a key)."""
    from pydantic import ValidationError

    try:
        return Settings(**overrides)
    except ValidationError as exc:
        for error in exc.errors():
            typer.echo(f"sevln: {error['msg'].removeprefix('Value error, ')}", err=True)
        raise typer.Exit(code=2) from None


def check_bind(settings: Settings, host: str) -> None:
    """Refuse to listen beyond loopback when no API keys are configured."""
    if settings.open_mode and not is_loopback(host):
        raise typer.BadParameter(
            f"refusing to bind {host}: no API keys are configured (set SEVLN_API_KEYS='key:role,...'), "
            "so the server may only listen on loopback",
            param_hint="--host",
        )


@cli.command()
def serve(
    host: Annotated[str | None, typer.Option(help="address to bind (default SEVLN_HOST)")] = None,
    port: Annotated[int | None, typer.Option(help="port (default SEVLN_PORT)")] = None,
    log_level: Annotated[str, typer.Option(help="uvicorn log level")] = "info",
    llm_base_url: Annotated[
        str | None,
        typer.Option(
            help="OpenAI-compatible endpoint, e.g. http://127.0.0.1:8080/v1 (default SEVLN_LLM_BASE_URL)"
        ),
    ] = None,
    llm_model: Annotated[
        str | None, typer.Option(help="model name at that endpoint (default SEVLN_LLM_MODEL)")
    ] = None,
    llm_api_key: Annotated[
        str | None, typer.Option(help="bearer key for the endpoint (default SEVLN_LLM_API_KEY)")
    ] = None,
    default_policy: Annotated[
        str | None,
        typer.Option(
            help="builtin | llm: the policy of sessions whose config names none (SEVLN_DEFAULT_POLICY)"
        ),
    ] = None,
) -> None:
    """Run the API with the embedded reflection worker (SQLite + Chroma under ./var by default)."""
    import uvicorn

    from app.main import create_app

    if default_policy not in (None, "builtin", "llm"):
        raise typer.BadParameter("--default-policy is builtin or llm", param_hint="--default-policy")
    overrides: dict[str, Any] = {
        key: value
        for key, value in (
            ("llm_base_url", llm_base_url),
            ("llm_model", llm_model),
            ("llm_api_key", llm_api_key),
            ("default_policy", default_policy),
        )
        if value is not None
    }
    settings = load_settings(**overrides)
    if settings.default_policy == "llm" and not settings.llm_configured:
        raise typer.BadParameter(
            "the llm default policy needs an LLM: pass --llm-base-url and --llm-model "
            "(or set SEVLN_LLM_BASE_URL and SEVLN_LLM_MODEL)",
            param_hint="--default-policy",
        )
    bind = host or settings.host
    check_bind(settings, bind)
    # SIGTERM: stop accepting, let in-flight requests finish for up to SEVLN_SHUTDOWN_GRACE_S, then the
    # lifespan stops the embedded worker, which hands its leased job back (docs/service.md, "Shutdown")
    uvicorn.run(
        create_app(settings),
        host=bind,
        port=port or settings.port,
        log_level=log_level,
        timeout_graceful_shutdown=max(1, math.ceil(settings.shutdown_grace_s)),
    )


@cli.command()
def worker(
    burst: Annotated[bool, typer.Option(help="exit once the queue is empty (for scripts and tests)")] = False,
    log_level: Annotated[str, typer.Option(help="logging level")] = "info",
) -> None:
    """Run reflection workers only (the scaled deployment, with a queue at SEVLN_QUEUE_URL)."""
    settings = load_settings()
    if not settings.queue_url:
        typer.echo(
            "sevln worker runs workers against a shared queue and needs SEVLN_QUEUE_URL (e.g. redis://...); "
            "without one, `sevln serve` already runs the embedded worker.",
            err=True,
        )
        raise typer.Exit(code=2)
    import logging

    from app.workers.arq_worker import supervise

    logging.basicConfig(level=log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    asyncio.run(supervise(settings, burst=burst))


@cli.command()
def reindex(
    check: Annotated[
        bool, typer.Option("--check", help="only compare SQL with the index; exit 1 when they differ")
    ] = False,
) -> None:
    """Rebuild the Chroma experience and lesson indexes from SQL (the system of record), or with --check report
    where they differ from it (active ids the index lacks, entries SQL lacks or holds inactive, other versions,
    experiences whose lessons the lesson index holds otherwise)."""
    if check:
        found = asyncio.run(_check_index(load_settings()))
        for kind, ids in (
            ("missing from the index", found.missing),
            ("in the index, not active in SQL", found.extra),
            ("at another version in the index", found.stale),
            ("with other lessons in the lesson index", found.lessons_differ),
        ):
            if ids:
                shown = ", ".join(ids[:20]) + (f" and {len(ids) - 20} more" if len(ids) > 20 else "")
                typer.echo(f"{len(ids)} {kind}: {shown}")
        typer.echo(
            f"{found.sql_active} active in SQL, {found.indexed} in the index, {found.pending_marks} outbox "
            f"marks pending: {'consistent' if found.consistent else 'DIVERGENT'}"
        )
        if not found.consistent:
            raise typer.Exit(code=1)
        return
    count = asyncio.run(_reindex(load_settings()))
    typer.echo(f"reindexed {count} experiences")


async def _reindex(settings: Settings) -> int:
    from app.bootstrap import close_resources, open_resources
    from app.observability import ServiceMetrics

    resources = await open_resources(settings, ServiceMetrics(), sync_index=False, warm_options=False)
    try:
        return await resources.experiences.reindex()
    finally:
        await close_resources(resources, owns_llm=True)


async def _check_index(settings: Settings) -> Any:
    from app.bootstrap import close_resources, open_resources
    from app.observability import ServiceMetrics

    resources = await open_resources(
        settings, ServiceMetrics(), follow_events=False, sync_index=False, warm_options=False
    )
    try:
        return await resources.experiences.divergence()
    finally:
        await close_resources(resources, owns_llm=True)


def openapi_document() -> dict:
    """The OpenAPI schema of the app (no startup needed)."""
    from app.main import create_app

    return create_app(Settings(_env_file=None)).openapi()  # type: ignore[call-arg]


def render_openapi() -> str:
    return json.dumps(openapi_document(), indent=2, sort_keys=True, ensure_ascii=False) + "\n"


@cli.command("export-openapi")
def export_openapi(
    out: Annotated[Path, typer.Option(help="where to write the schema")] = OPENAPI_PATH,
    check: Annotated[bool, typer.Option(help="fail if the file differs instead of writing it")] = False,
) -> None:
    """Write openapi/openapi.json (or check that it is current)."""
    text = render_openapi()
    if check:
        if not out.exists() or out.read_text() != text:
            typer.echo(f"{out} is stale: run `sevln export-openapi`", err=True)
            raise typer.Exit(code=1)
        typer.echo(f"{out} is current")
        return
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    typer.echo(f"wrote {out}")


def _register_research_commands() -> None:
    """`sevln run` and `sevln data` live beside the text worlds; other packages (the benchmark) add their
    sub-commands through the `sevln.commands` entry-point group, so the service never imports them."""
    from importlib.metadata import entry_points

    from app.sim.data import data_app
    from app.sim.experiment import run_command

    cli.command("run")(run_command)
    cli.add_typer(data_app, name="data")
    for entry in entry_points(group="sevln.commands"):
        cli.add_typer(entry.load(), name=entry.name)


_register_research_commands()


def main() -> None:
    cli()


if __name__ == "__main__":
    main()
