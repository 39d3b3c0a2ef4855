"""Per-object stage status codes of a store (`status/<stage>`, docs/stores.md)."""

PENDING, OK, FAILED = 0, 1, 2
STATUS_NAMES = {PENDING: "pending", OK: "ok", FAILED: "failed"}
