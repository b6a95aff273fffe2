"""Target sources: every one has ``poll() -> Target | None`` (newest wins, never blocks) and ``close()``."""
