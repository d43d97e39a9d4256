"""The TiL backend: FastAPI app, catalog, run archives, live streams (DESIGN 1, 7)."""
