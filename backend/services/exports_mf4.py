"""ASAM MDF 4.10 export of a run archive (backend/services/archive.py): `export_mf4`.

* Trace: one channel group per topic, acquisition name `/til/<topic>`, its own time master `time` [s] (sim
  time, exactly tick * 250e-6), float64 channels with the unit and description (as the channel comment) of
  the signal schema rt_worker/signals.py, every topic at its archive rate; group comment "TiL topic <topic>
  at <rate> Hz".
* Value-to-text tables: a discrete channel (`discrete` in the signal schema) whose CAN signal in the link's
  DBC (rt_worker/worker/can_bus.DBC, maps/can/til.dbc) has a VAL_ table gets that table as a value-to-text
  conversion (MDF TABX), its values the physical ones (raw * factor + offset: gear -1 "R", 0 "N", 1 "1",
  ...): gear (the DBC's gear_actual, the TCU's engaged gear), gear_request, selector, shift_phase,
  lockup_state. The other discrete channels (torque_reduction_request, tire modes, misfire cylinder) have
  no table there and stay plain numbers. Readers show the text; the number stays (asammdf: get(raw=True)).
* CAN: the frames of the ECU<->TCU link as ASAM MDF bus logging, one channel group (acquisition name and
  source "CAN", bus type CAN, bus-event flags) holding the `CAN_DataFrame` structure: BusChannel (1), ID,
  IDE (0: 11-bit ids), DLC, DataLength, DataBytes (8 bytes), Dir (as seen by the ECU node, whose bus the
  cell logs: 1 Tx, sent by the ECU emulation; 0 Rx, sent by the TCU), at tick * 250e-6. asammdf's
  `extract_bus_logging({"CAN": [("maps/can/til.dbc", 0)]})` or CANape with the same DBC decodes it into
  the ECU and TCU signals. The DBC is not embedded in the file.
* Events: each run event (state changes, alarms, operator actions, gaps, ...) an MDF event block (EVBLOCK,
  type marker, no scope: the whole measurement) at its archive log time (sim seconds from the start,
  sync_base 1 * sync_factor t), its name a one-line text ("state: from=ready, to=running, reason=start"),
  its cause user (operator actions), error (alarms, errors) or tool (the rest), its comment an EVcomment
  whose TX is the event as JSON, so the events round-trip losslessly without a channel of their own.
* Header: start time = the archive's start_time_ns (UTC); comment = an HDcomment whose TX names the run and
  whose common_properties hold the til.run and til.summary metadata records as trees.
* Memory: the trace is read and appended in windows of sim time (exports.WINDOW_S; MDF.append for a topic's
  first window, MDF.extend after); asammdf writes the appended samples to its temporary file, so the trace
  part stays bounded (measured: the same peak RSS for 60 s and 180 s archives). Events and CAN frames are
  read whole (an FTP-75's 750k frames: some tens of MB).
"""

from __future__ import annotations

import functools
import json
import xml.etree.ElementTree as ET
from datetime import UTC, datetime
from pathlib import Path

import cantools
import numpy as np
from asammdf import MDF, Signal, Source
from asammdf.blocks import v4_constants as v4c
from asammdf.blocks.v4_blocks import EventBlock

from backend.services import archive, exports
from rt_worker.signals import SIGNALS, by_name
from rt_worker.worker.can_bus import DBC

BUS_CHANNEL = 1
# a trace channel's CAN signal where the names differ: the trace's gear is the gear the TCU reports
DBC_SIGNAL = {"gear": "gear_actual"}
CAN_DTYPE = np.dtype([("CAN_DataFrame.BusChannel", np.uint8), ("CAN_DataFrame.ID", "<u4"),
                      ("CAN_DataFrame.IDE", np.uint8), ("CAN_DataFrame.DLC", np.uint8),
                      ("CAN_DataFrame.DataLength", np.uint8), ("CAN_DataFrame.DataBytes", np.uint8, (8,)),
                      ("CAN_DataFrame.Dir", np.uint8)])
EVENT_CAUSE = {"operator": v4c.EVENT_CAUSE_USER, "alarm": v4c.EVENT_CAUSE_ERROR, "error": v4c.EVENT_CAUSE_ERROR}
_NOT_IN_NAME = ("type", "run", "sim_time_s", "wall_time", "seq")


def _describe(name: str) -> tuple[str, str]:
    try:
        s = by_name(name)
        return s.unit, s.description
    except KeyError:  # a channel an older schema had
        return "", ""


@functools.cache
def _value_tables() -> dict[str, tuple[tuple[float, str], ...]]:
    """{discrete trace channel: ((physical value, text), ...)} from the DBC's VAL_ tables (module docstring)."""
    db = cantools.database.load_file(str(DBC), strict=True)
    can = {s.name: s for m in db.messages for s in m.signals}
    tables = {}
    for s in SIGNALS:
        sig = can.get(DBC_SIGNAL.get(s.name, s.name))
        if s.discrete and sig is not None and sig.choices:
            choices = sorted(sig.choices.items())
            tables[s.name] = tuple((raw * sig.scale + sig.offset, str(text)) for raw, text in choices)
    return tables


def value_to_text(name: str) -> dict | None:
    """asammdf's conversion dict for the channel's value-to-text table (a new one each call: asammdf edits it)."""
    table = _value_tables().get(name)
    if table is None:
        return None
    return {k: v for i, (value, text) in enumerate(table) for k, v in ((f"val_{i}", value), (f"text_{i}", text))}


def _header_comment(meta: dict[str, dict[str, str]], source: str) -> str:
    root = ET.Element("HDcomment")
    run = meta.get("til.run", {})
    ET.SubElement(root, "TX").text = f"TiL run {run.get('run_id', '')} exported from {source}".replace("  ", " ")
    common = ET.SubElement(root, "common_properties")
    for name, record in meta.items():
        tree = ET.SubElement(common, "tree", name=name)
        for k, v in record.items():
            ET.SubElement(tree, "e", name=k).text = v
    return ET.tostring(root, encoding="unicode")


def _event_block(time_s: float, event: dict) -> EventBlock:
    kind = str(event.get("type", "unknown"))
    details = ", ".join(f"{k}={v}" for k, v in event.items() if k not in _NOT_IN_NAME)
    block = EventBlock(event_type=v4c.EVENT_TYPE_MARKER, sync_type=v4c.EVENT_SYNC_TYPE_S,
                       range_type=v4c.EVENT_RANGE_TYPE_POINT, cause=EVENT_CAUSE.get(kind, v4c.EVENT_CAUSE_TOOL),
                       flags=0, sync_base=1, sync_factor=float(time_s))
    block.name = f"{kind}: {details}" if details else kind
    comment = ET.Element("EVcomment")
    ET.SubElement(comment, "TX").text = json.dumps(event)
    block.comment = ET.tostring(comment, encoding="unicode")
    return block


def _can_frames(can: np.ndarray) -> Signal:
    """The archive's CAN frames (can_bus.TRACE_DTYPE) as the bus-logging CAN_DataFrame structure."""
    can = can[np.argsort(can["tick"], kind="stable")]
    frames = np.zeros(len(can), CAN_DTYPE)
    frames["CAN_DataFrame.BusChannel"] = BUS_CHANNEL
    frames["CAN_DataFrame.ID"] = can["frame_id"]
    frames["CAN_DataFrame.DLC"] = can["dlc"]
    frames["CAN_DataFrame.DataLength"] = np.minimum(can["dlc"], 8)
    frames["CAN_DataFrame.DataBytes"] = can["data"]
    frames["CAN_DataFrame.Dir"] = can["direction"]
    source = Source("CAN", f"CAN{BUS_CHANNEL}", f"ECU<->TCU link of the TiL cell ({DBC.name}), logged by the ECU node",
                    Source.SOURCE_BUS, Source.BUS_TYPE_CAN)
    return Signal(frames, can["time_s"], name="CAN_DataFrame", source=source,
                  comment="CAN data frames; Dir 1 Tx (sent by the ECU), 0 Rx (sent by the TCU)")


def export_mf4(mcap_path, out_path, *, include_can: bool = True, include_events: bool = True,
               compression: int = 2) -> Path:
    """MDF 4.10 file at out_path (overwritten; layout in the module docstring). compression as asammdf's save:
    0 none, 1 deflate, 2 transposed deflate (the default: about half the size of the MCAP archive, ~7 % slower
    than 0)."""
    meta = archive.read_metadata(mcap_path)  # NotAnArchiveError for anything else
    layout = archive.topic_layout(mcap_path)
    mdf = MDF(version="4.10")
    try:
        start_ns = int(meta["til.run"]["start_time_ns"])
        mdf.header.start_time = datetime.fromtimestamp(start_ns / 1e9, UTC)
        mdf.header.comment = _header_comment(meta, Path(mcap_path).name)
        groups: dict[str, int] = {}
        for window in archive.iter_topics(mcap_path, window_s=exports.WINDOW_S):
            for topic, a in window.items():
                names = list(a.dtype.names[1:])
                if topic not in groups:
                    sigs = [Signal(np.ascontiguousarray(a[n]), a["time_s"], name=n, unit=_describe(n)[0],
                                   comment=_describe(n)[1], conversion=value_to_text(n)) for n in names]
                    rate = layout.get(topic, ("?",))[0]
                    mdf.append(sigs, acq_name=archive.topic_path(topic), comment=f"TiL topic {topic} at {rate} Hz",
                               common_timebase=True)
                    groups[topic] = len(mdf.groups) - 1
                else:
                    mdf.extend(groups[topic], [(a["time_s"], None), *[(np.ascontiguousarray(a[n]), None)
                                                                      for n in names]])
        if include_events:
            mdf.events.extend(_event_block(t, e) for t, e in archive.read_events(mcap_path, with_times=True))
        if include_can:
            can = archive.read_can(mcap_path)
            if len(can):
                mdf.append([_can_frames(can)], comment="TiL ECU<->TCU CAN link")
        return Path(mdf.save(out_path, overwrite=True, compression=compression))
    finally:
        mdf.close()
