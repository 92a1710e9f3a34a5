"""Session recording: Zenoh streams to rotated MCAP files (writer, recorder process, log tools)."""
from rus_service.recording.logtools import log_info, log_recover
from rus_service.recording.recorder import RecorderProcess, run_recorder, start_recorder_process
from rus_service.recording.writer import RotationPolicy, SessionWriter

__all__ = ["RecorderProcess", "RotationPolicy", "SessionWriter", "log_info", "log_recover", "run_recorder",
           "start_recorder_process"]
