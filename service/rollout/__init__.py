"""Safe rollout of `/v1` policies: challengers that learn off the log, scored by confidence sequences,
promoted on a bound and rolled back by a guard (docs/rollout.md)."""
