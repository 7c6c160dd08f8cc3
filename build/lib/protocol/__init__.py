"""Key expressions (``keys``) and message schemas (``messages``) shared by every service."""

from . import keys
from .messages import (SCHEMA_VERSION, CodebookUpdate, EpisodeSummary, LearnerCounters, LearnerStatus, Message,
                       MonitorStatus, ProtocolError, QTableSnapshot, TransitionBatch, decode,
                       decode_array, decode_counted, encode, encode_array)

__all__ = ["SCHEMA_VERSION", "CodebookUpdate", "EpisodeSummary", "LearnerCounters", "LearnerStatus", "Message",
           "MonitorStatus", "ProtocolError", "QTableSnapshot", "TransitionBatch", "decode",
           "decode_array", "decode_counted", "encode", "encode_array", "keys"]
