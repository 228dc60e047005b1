"""The `pgs` command: serve, migrate (and, as they arrive, worker and jobs)."""

from __future__ import annotations

import argparse
import logging
import sys

from pydantic import ValidationError

from service.config import Settings


def load_settings() -> Settings:
    """Settings from the environment, or exit with a message naming each bad variable."""
    try:
        return Settings()
    except ValidationError as exc:
        lines = [f"  PGS_{'_'.join(str(p) for p in e['loc']).upper()}: {e['msg']}" for e in exc.errors()]
        sys.exit("pgs: invalid configuration:\n" + "\n".join(lines))


def cmd_migrate(_args: argparse.Namespace) -> None:
    from service.migrate import upgrade

    settings = load_settings()
    upgrade(settings.database_url)
    print(f"pgs: database at head ({_redact(settings.database_url)})")


def cmd_serve(args: argparse.Namespace) -> None:
    import uvicorn

    from service.migrate import upgrade

    settings = load_settings()
    host = args.host or settings.host
    port = args.port or settings.port
    upgrade(settings.database_url)
    logging.basicConfig(
        level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s %(message)s"
    )
    print(
        f"pgs: serving on http://{host}:{port} (docs at /docs), database {_redact(settings.database_url)}",
        flush=True,
    )
    uvicorn.run(
        "service.app:create_app",
        factory=True,
        host=host,
        port=port,
        log_level=settings.log_level,
        workers=args.api_processes,
        timeout_graceful_shutdown=10,
    )


def _redact(url: str) -> str:
    head, sep, tail = url.rpartition("@")
    return f"{head.split('://')[0]}://***@{tail}" if sep else url


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pgs", description="Policy-gradient learning service.")
    sub = parser.add_subparsers(dest="command", required=True)

    serve = sub.add_parser("serve", help="apply migrations, then serve the HTTP API")
    serve.add_argument("--host", help="address to listen on (default PGS_HOST, 127.0.0.1)")
    serve.add_argument("--port", type=int, help="port (default PGS_PORT, 8000)")
    serve.add_argument("--api-processes", type=int, default=1, help="uvicorn worker processes for the API")
    serve.set_defaults(func=cmd_serve)

    migrate = sub.add_parser("migrate", help="upgrade the database schema to the newest revision")
    migrate.set_defaults(func=cmd_migrate)
    return parser


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    args.func(args)


if __name__ == "__main__":
    main()
