"""The HTTP layer: thin routers that translate requests into calls of ``app.market``."""
