"""Calibration jobs over batches of simulations: the ECU's torque cut (`torque_cut`), the batch runner they
share (`batch`: local process pool or Dask), the report figure (`report`) and `til calibrate` (`commands`).

Python API (what the backend calls):
    from rt_worker.calibration import calibrate, apply, CalibrationCancelled, CalibrationError
    result = calibrate(pedals, shifts, workers=None, cluster=None, progress=cb, cancel=event)
    apply(result, param_set)          # the atomic write of maps/params/<set>/torque_cut.json
"""

from rt_worker.calibration.batch import Cancelled, run_tasks
from rt_worker.calibration.torque_cut import (
    REDUCED_SEARCH,
    CalibrationCancelled,
    CalibrationError,
    CostWeights,
    SearchSettings,
    apply,
    calibrate,
    read_provenance,
    shift_cost,
)

__all__ = ["REDUCED_SEARCH", "CalibrationCancelled", "CalibrationError", "Cancelled", "CostWeights", "SearchSettings",
           "apply", "calibrate", "read_provenance", "run_tasks", "shift_cost"]
