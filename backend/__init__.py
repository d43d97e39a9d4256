"""TiL backend (FastAPI): scenarios, runs, MCAP archive, live traces and calibration jobs (DESIGN.md §1).

Not written yet; it comes with the backend issue.
"""
