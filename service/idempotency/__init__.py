"""Idempotent retries: the `Idempotency-Key` header of any POST (see docs/api.md)."""
