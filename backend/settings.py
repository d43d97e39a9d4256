"""All of the backend's settings in one place (pydantic-settings): `til serve` flags, or TIL_* environment
variables (TIL_DATA_DIR, TIL_DATABASE_URL, TIL_WORKER_COMMAND_ADDRESS, ...)."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

ROLES = ("viewer", "operator", "admin")  # each may do what the ones before it may


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="TIL_", extra="forbid")

    data_dir: Path = Field(Path("data"), description="catalog, run archives, admin token, worker log")
    host: str = Field("127.0.0.1", description="HTTP bind address (0.0.0.0 in a container)")
    port: int = Field(8000, ge=0, le=65535)
    database_url: str | None = Field(None, description="SQLAlchemy URL; default sqlite in data_dir")
    # a remote worker (DESIGN 1: the worker may run on the real-time target); None = spawn one here
    worker_command_address: str | None = None
    worker_trace_address: str | None = None
    worker_keys_dir: Path | None = Field(None, description="the worker link's CURVE keys (default DATA/worker-keys, "
                                                           "made on first start; copy it to a remote worker)")
    worker_watchdog_s: float = Field(0.5, gt=0, description="the worker stops safely after this long unheard")
    heartbeat_s: float = Field(0.1, gt=0)
    worker_lost_after_s: float = Field(3.0, gt=0, description="a remote worker silent this long is lost")
    load_timeout_s: float = Field(900.0, gt=0, description="a load may compile the tick functions first")
    rerun_live: bool = Field(False, description="also stream every run to a rerun gRPC server on 127.0.0.1")
    rerun_port: int = Field(0, ge=0, le=65535)
    max_upload_bytes: int = Field(5_000_000, gt=0)
    min_free_disk_bytes: int = Field(200_000_000, ge=0, description="a run starts, and goes on, only with this "
                                                                   "much free disk for its archive")
    archive_rates_hz: dict[str, float] = Field(default_factory=dict, description="per-topic MCAP rates")
    calibration_workers: int | None = Field(None, ge=1, le=256, description="local processes (default: cores)")
    calibration_cluster: str | None = Field(None, description="a Dask scheduler address for calibrations")

    @property
    def database(self) -> str:
        return self.database_url or f"sqlite:///{(self.data_dir / 'catalog.sqlite').resolve()}"

    @property
    def keys_dir(self) -> Path:
        return self.worker_keys_dir or self.data_dir / "worker-keys"

    @property
    def runs_dir(self) -> Path:
        return self.data_dir / "runs"
