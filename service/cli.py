"""The `pgs` command: serve, migrate, worker, keys, jobs watch, train, evaluate, backup, restore."""

from __future__ import annotations

import argparse
import ipaddress
import logging
import os
import shutil
import signal
import sys
import tempfile
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING

from service.auth.cli import add_parser as add_keys_parser
from service.process import configure_logging, load_settings
from service.queue.supervisor import Supervisor

if TYPE_CHECKING:
    from fastapi import FastAPI  # not at run time: `pgs worker` loads no web framework


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to anything


def cmd_migrate(_args: argparse.Namespace) -> None:
    from service.migrate import upgrade

    settings = load_settings()
    upgrade(settings.database_url)
    print(f"pgs: database at head ({_redact(settings.database_url)})")


def cmd_serve(args: argparse.Namespace) -> None:
    import uvicorn

    from service.chores.schedule import WORKER_CHORES
    from service.migrate import upgrade
    from service.observability.logs import logging_config
    from service.tasks import WORKER_TASKS

    settings = load_settings()
    host = args.host or settings.host
    port = args.port or settings.port
    if settings.auth == "disabled" and not is_loopback(host) and not args.insecure_bind:
        sys.exit(
            f"pgs serve: refusing to listen on {host}: authentication is disabled (PGS_AUTH=disabled), so "
            "anyone who can reach this address could read and change every policy and job. Set "
            "PGS_AUTH=required and make keys with `pgs keys create NAME`, or pass --insecure-bind if "
            "this network is trusted."
        )
    upgrade(settings.database_url)
    configure_logging(settings)
    metrics_dir = None
    if args.api_processes > 1 and not os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
        # Every API process counts its requests into this directory; /metrics sums them.
        metrics_dir = os.environ["PROMETHEUS_MULTIPROC_DIR"] = tempfile.mkdtemp(prefix="pgs-metrics-")
    banner = (
        f"serving on http://{host}:{port} (docs at /docs), database {_redact(settings.database_url)}, "
        f"{args.workers} worker process(es)"
    )
    if settings.log_format == "json":  # every line of output stays JSON
        logging.getLogger("service.cli").warning(banner)
    else:
        print(f"pgs: {banner}", flush=True)
    workers = None
    if args.workers > 0:
        workers = Supervisor(args.workers, WORKER_TASKS, chores=WORKER_CHORES).start()
    # uvicorn finishes the requests in flight at SIGTERM/SIGINT, then raises the signal again
    # with the handlers it found installed: these, so that the job workers are stopped (below)
    # and the exit status is 0 after a graceful shutdown.
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, _exit_after_graceful_shutdown)
    try:
        uvicorn.run(
            "service.cli:serve_app",
            factory=True,
            host=host,
            port=port,
            log_level=settings.log_level,
            workers=args.api_processes,
            timeout_graceful_shutdown=10,
            log_config=logging_config(settings.log_level, settings.log_format),
            access_log=False,  # ours (logger pgs.access) carries the request id and the route's timing
        )
    finally:
        if workers is not None:
            workers.stop(timeout=settings.shutdown_grace_seconds + 5)
        if metrics_dir is not None:
            shutil.rmtree(metrics_dir, ignore_errors=True)


def serve_app() -> FastAPI:
    """The application of `pgs serve`, built by uvicorn in every API process: `create_app` with the
    garbage collector tuned for serving once the app has started (service/gc_tuning.py)."""
    from service.app import create_app

    return create_app(tune_gc=True)


def _exit_after_graceful_shutdown(_signum: int, _frame: FrameType | None) -> None:
    raise SystemExit(0)


def cmd_worker(args: argparse.Namespace) -> None:
    from service.chores.schedule import WORKER_CHORES
    from service.migrate import upgrade
    from service.queue.worker import Worker
    from service.tasks import WORKER_TASKS

    if args.concurrency < 1:
        sys.exit("pgs worker: --concurrency must be at least 1")
    settings = load_settings()
    configure_logging(settings)
    if not args.no_migrate:
        upgrade(settings.database_url)
    if args.concurrency == 1:
        Worker(settings, WORKER_TASKS, chores=WORKER_CHORES).run(burst=args.burst)
        return
    supervisor = Supervisor(args.concurrency, WORKER_TASKS, chores=WORKER_CHORES, burst=args.burst).start()
    supervisor.wait()


def cmd_keys(args: argparse.Namespace) -> None:
    from service.auth.cli import run
    from service.migrate import upgrade
    from service.personalizer.logs import loops_by_owner

    settings = load_settings()
    upgrade(settings.database_url)
    sys.exit(run(args, settings.database_url, loops_of=loops_by_owner))


def cmd_jobs_watch(args: argparse.Namespace) -> None:
    from service.jobs.cli import watch

    sys.exit(watch(args.url, args.job_id))


def cmd_train(args: argparse.Namespace) -> None:
    from service.jobs.cli import train

    sys.exit(train(args))


def cmd_evaluate(args: argparse.Namespace) -> None:
    from service.evaluation.cli import evaluate

    sys.exit(evaluate(args))


def cmd_challengers(args: argparse.Namespace) -> None:
    from service.rollout.cli import challengers

    sys.exit(challengers(args))


def cmd_backup(args: argparse.Namespace) -> None:
    from service.backup import BackupError, backup

    settings = load_settings()
    try:
        backup(settings.database_url, Path(args.file), busy_timeout_s=settings.sqlite_busy_timeout_ms / 1000)
    except BackupError as exc:
        sys.exit(f"pgs backup: {exc}")
    print(f"pgs: backed up {_redact(settings.database_url)} to {args.file} (integrity check ok)")


def cmd_restore(args: argparse.Namespace) -> None:
    from service.backup import BackupError, restore

    settings = load_settings()
    try:
        restore(settings.database_url, Path(args.file))
    except BackupError as exc:
        sys.exit(f"pgs restore: {exc}")
    print(f"pgs: restored {args.file} into {_redact(settings.database_url)} (integrity check ok)")


def _count(value: str) -> int:
    n = int(value)
    if not 0 <= n <= 256:
        raise argparse.ArgumentTypeError(f"must be between 0 and 256, got {n}")
    return n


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
    serve.add_argument(
        "--workers", type=_count, default=1, help="job worker processes started beside the API (0: none)"
    )
    serve.add_argument(
        "--insecure-bind",
        action="store_true",
        help="listen on a non-loopback address even with PGS_AUTH=disabled",
    )
    serve.set_defaults(func=cmd_serve)

    worker = sub.add_parser("worker", help="work training jobs from the queue")
    worker.add_argument("--concurrency", type=_count, default=1, help="worker processes (default 1)")
    worker.add_argument("--burst", action="store_true", help="exit when no job is left to claim")
    worker.add_argument("--no-migrate", action="store_true", help="do not upgrade the schema first")
    worker.set_defaults(func=cmd_worker)

    add_keys_parser(sub).set_defaults(func=cmd_keys)

    url_help = "the service's URL (default http://PGS_HOST:PGS_PORT)"
    jobs = sub.add_parser("jobs", help="training jobs of a running service")
    jobs_sub = jobs.add_subparsers(dest="jobs_command", required=True)
    watch = jobs_sub.add_parser("watch", help="follow a job with a progress bar until it ends")
    watch.add_argument("job_id")
    watch.add_argument("--url", help=url_help)
    watch.set_defaults(func=cmd_jobs_watch)

    train = sub.add_parser("train", help="submit a training job to a running service and follow it")
    train.add_argument("environment", choices=["puck-world", "hello-world", "puck_world", "hello_world"])
    train.add_argument("--epochs", type=int, default=2000)
    train.add_argument("--seed", type=int)
    train.add_argument("--learning-rate", type=float)
    train.add_argument("--objective", choices=["probability", "log_probability"])
    train.add_argument("--trajectories-per-update", type=int)
    train.add_argument("--from-policy")
    train.add_argument("--priority", type=int)
    train.add_argument("--no-watch", action="store_true", help="print the job and return at once")
    train.add_argument("--url", help=url_help)
    train.set_defaults(func=cmd_train)

    from service.evaluation.cli import add_parser as add_evaluate_parser

    add_evaluate_parser(sub, url_help).set_defaults(func=cmd_evaluate)

    from service.rollout.cli import add_parser as add_challengers_parser

    add_challengers_parser(sub, url_help).set_defaults(func=cmd_challengers)

    backup = sub.add_parser("backup", help="copy the SQLite database, consistently, while the service runs")
    backup.add_argument("file", help="where the copy goes (replaced atomically if it exists)")
    backup.set_defaults(func=cmd_backup)
    restore = sub.add_parser(
        "restore", help="replace the SQLite database with a backup (refused while in use)"
    )
    restore.add_argument("file", help="a file written by `pgs backup`")
    restore.set_defaults(func=cmd_restore)

    migrate = sub.add_parser("migrate", help="upgrade the database schema to the newest revision")
    migrate.set_defaults(func=cmd_migrate)
    return parser


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    args.func(args)


if __name__ == "__main__":
    main()
