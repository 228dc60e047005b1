"""`pgs keys create|list|revoke`: API keys, made and revoked by an operator with database access."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable

from sqlalchemy.orm import Session

from service.auth.keys import create_key, list_keys, revoke_key
from service.db import make_engine, make_sessionmaker, transaction
from service.errors import NotFound

LoopsOf = Callable[[Session], dict[str, str]]
"""A key id -> its Personalizer loop's id, for `keys list` (given by service/cli.py: this package
imports no feature)."""


def run(args: argparse.Namespace, database_url: str, *, loops_of: LoopsOf | None = None) -> int:
    engine = make_engine(database_url)
    try:
        with transaction(make_sessionmaker(engine)) as session:
            if args.keys_command == "create":
                new = create_key(session, args.name)
                print(new.token)
                print(
                    f"pgs: key pgs_{new.key.id} ({new.key.name!r}) created. This is the only time it is "
                    "shown; send it as `Authorization: Bearer <key>` (the Personalizer API, "
                    "/personalizer, takes it as `Ocp-Apim-Subscription-Key: <key>`).",
                    file=sys.stderr,
                )
            elif args.keys_command == "list":
                keys = list_keys(session)
                loops = loops_of(session) if loops_of is not None else {}
                print(
                    f"{'ID':<21} {'NAME':<24} {'CREATED (UTC)':<20} {'PERSONALIZER LOOP':<36} REVOKED (UTC)"
                )
                for key in keys:
                    revoked = f"{key.revoked_at:%Y-%m-%d %H:%M:%S}" if key.revoked_at else "-"
                    created = f"{key.created_at:%Y-%m-%d %H:%M:%S}"
                    loop = loops.get(key.id, "-")
                    print(f"pgs_{key.id:<17} {key.name:<24} {created}  {loop:<36} {revoked}")
            else:
                key = revoke_key(session, args.key)
                when = f"{key.revoked_at:%Y-%m-%d %H:%M:%S}"
                print(f"pgs: key pgs_{key.id} ({key.name!r}) revoked at {when} UTC")
    except NotFound as exc:
        print(f"pgs keys: {exc.detail}", file=sys.stderr)
        return 1
    finally:
        engine.dispose()
    return 0


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:  # type: ignore[type-arg]
    keys: argparse.ArgumentParser = sub.add_parser("keys", help="API keys: create, list, revoke")
    keys_sub = keys.add_subparsers(dest="keys_command", required=True)
    create = keys_sub.add_parser("create", help="make a key and print it (once)")
    create.add_argument("name", help="who or what the key is for")
    keys_sub.add_parser("list", help="every key: id, name, created, its Personalizer loop, revoked")
    revoke = keys_sub.add_parser("revoke", help="refuse a key from now on")
    revoke.add_argument("key", help="the key's id (pgs_...) or its name")
    return keys
