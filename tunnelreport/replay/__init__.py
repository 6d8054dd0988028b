"""Flight logs: MCAP writer, MCAP / ROS 1 / ROS 2 bag reader, topic contract and remapping.

Public API (imported lazily so ``import tunnelreport.replay`` stays cheap)::

    from tunnelreport.replay import FlightLogWriter, open_log, load_topic_map, decode_image
"""

from __future__ import annotations

from typing import Any

_EXPORTS = {
    "FlightLogWriter": "tunnelreport.replay.writer",
    "WriteStats": "tunnelreport.replay.writer",
    "encode_image": "tunnelreport.replay.writer",
    "open_log": "tunnelreport.replay.reader",
    "FlightLog": "tunnelreport.replay.reader",
    "ReadStats": "tunnelreport.replay.reader",
    "TopicInfo": "tunnelreport.replay.reader",
    "AttachmentInfo": "tunnelreport.replay.reader",
    "LogDamageError": "tunnelreport.replay.reader",
    "decode_image": "tunnelreport.replay.reader",
    "load_topic_map": "tunnelreport.replay.contract",
    "write_fake_flight": "tunnelreport.replay.fake",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    mod = _EXPORTS.get(name)
    if mod is None:
        raise AttributeError(f"module 'tunnelreport.replay' has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(mod), name)
