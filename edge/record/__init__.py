"""Record on the device, read recordings back, replay them through the apps.

- :mod:`edge.record.recorder`: :class:`Recorder` (MCAP + a python-can log per chunk, rotation, a disk
  budget, written off the loop thread) and :class:`RecordingBus` (the bus tap);
- :mod:`edge.record.reading`: :func:`open_log` for a recording directory or any CAN log
  ``can.LogReader`` reads;
- :mod:`edge.record.replay`: :func:`replay_can_app`, a recording through the same app code in lockstep;
- :mod:`edge.record.balancer` and :mod:`edge.record.balancer_replay`: the balancer's taps (camera,
  slot, IMU, encoders, motors) and its replay through the same inference and control roles.

Needs the ``record`` extra (``mcap``) to write or read MCAP; plain CAN logs need only python-can.
"""

from edge.record.reading import Cycle, Recording, open_log
from edge.record.recorder import Recorder, RecordingBus, recording_attachments
from edge.record.replay import ReplayBus, ReplayClock, ReplayResult, replay_can_app

__all__ = ["Cycle", "Recording", "open_log", "Recorder", "RecordingBus", "recording_attachments", "ReplayBus",
           "ReplayClock", "ReplayResult", "replay_can_app"]
