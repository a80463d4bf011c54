"""Load benchmark of the scaled deployment: N concurrent robot sessions across two API processes for a while;
zero 5xx, zero lost or duplicated steps, every finished session reflected (checked in PostgreSQL afterwards).

Without --api it starts the scaled topology as processes (two uvicorn APIs, one `sevln worker`, `chroma run`, a
fresh database on the local PostgreSQL, a flushed database of the local Redis) and stops it afterwards. With
--api (twice) it drives running servers; --database-url (or SEVLN_DATABASE_URL) must then reach their database.
Writes OUT/load.json and OUT/load.md and prints the Markdown; exits 1 when any check fails. Not a timed test:
run it by hand.

    .venv/bin/python bench/load.py --out var/load --robots 50 --duration 120
"""

from __future__ import annotations

import argparse
import asyncio
import os
import shlex
import sys
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from app.bench.load import LoadConfig, run_load, write_report  # noqa: E402
from app.bench.topology import (  # noqa: E402
    DEFAULT_REDIS,
    LOCAL_POSTGRES,
    ScaledTopology,
    conninfo_of,
    missing_requirements,
)


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="folder for load.json, load.md and the logs")
    parser.add_argument("--robots", type=int, default=50)
    parser.add_argument("--duration", type=float, default=120.0, help="seconds during which episodes start")
    parser.add_argument("--dataset", default="synthetic:test")
    parser.add_argument(
        "--data-dir", type=Path, default=None, help="R2R data (default SEVLN_DATA_DIR or ../shared/data)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--api",
        action="append",
        default=[],
        metavar="URL",
        help="a running API (give two); omit to start the topology",
    )
    parser.add_argument(
        "--database-url", default=None, help="with --api: the servers' database (SQLAlchemy URL)"
    )
    parser.add_argument(
        "--postgres-url", default=LOCAL_POSTGRES, help="server on which the topology's database is made"
    )
    parser.add_argument(
        "--redis-url", default=DEFAULT_REDIS, help="Redis database for the topology (flushed)"
    )
    parser.add_argument(
        "--embedder-processes",
        type=int,
        default=None,
        help="SEVLN_EMBEDDER_PROCESSES of the topology's processes",
    )
    parser.add_argument("--reflection-timeout", type=float, default=120.0)
    parser.add_argument("--request-timeout", type=float, default=60.0)
    args = parser.parse_args(argv)
    if args.robots < 1 or args.duration <= 0:
        parser.error("--robots must be at least 1 and --duration positive")
    if args.api and len(args.api) < 2:
        parser.error("give --api twice (robot i uses API i % 2)")
    return args


async def main_async(args: argparse.Namespace) -> int:
    cfg = LoadConfig(
        robots=args.robots,
        duration_s=args.duration,
        dataset=args.dataset,
        data_dir=args.data_dir,
        seed=args.seed,
        reflection_timeout_s=args.reflection_timeout,
        request_timeout_s=args.request_timeout,
    )
    command = shlex.join([".venv/bin/python", "bench/load.py", *sys.argv[1:]])
    report: dict[str, Any]
    if args.api:
        database_url = args.database_url or os.environ.get("SEVLN_DATABASE_URL")
        if not database_url:
            print(
                "with --api, give --database-url (or SEVLN_DATABASE_URL) to check the database",
                file=sys.stderr,
            )
            return 2
        report = await run_load(cfg, list(args.api), conninfo_of(database_url))
    else:
        why = missing_requirements(args.postgres_url, args.redis_url)
        if why:
            print(f"cannot start the scaled topology: {why}", file=sys.stderr)
            return 2
        topo = ScaledTopology(
            args.out / "topology",
            postgres_url=args.postgres_url,
            redis_url=args.redis_url,
            embedder_processes=args.embedder_processes,
        )
        print("[load] starting the scaled topology ...", file=sys.stderr, flush=True)
        await asyncio.to_thread(topo.start)
        try:
            print(
                f"[load] APIs {', '.join(topo.api_urls)}; database {topo.db_name}",
                file=sys.stderr,
                flush=True,
            )
            report = await run_load(cfg, topo.api_urls, topo.conninfo, alive=topo.check_alive)
        finally:
            await asyncio.to_thread(topo.stop)
    text = write_report(report, args.out, command)
    print(text)
    if not report["ok"]:
        print("FAILED:\n" + "\n".join(f"  - {f}" for f in report["failures"]), file=sys.stderr)
        for line in (report["details"]["check_failures"] + report["details"]["robot_errors"])[:20]:
            print(f"    {line}", file=sys.stderr)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    return asyncio.run(main_async(parse(argv)))


if __name__ == "__main__":
    sys.exit(main())
