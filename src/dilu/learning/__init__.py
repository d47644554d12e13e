"""Learning from experience: drive a policy, reflect on crashes, keep success frames, grow a memory.

`Learner` runs the loop and returns a `LearningReport`; its output folder holds a
crash-safe log (`dilu.learning.log`) that `read_learning_log` reads and a rerun
resumes from. `SuccessSampler` picks the frames of clean episodes worth keeping.
"""

from __future__ import annotations

from dilu.learning.learner import Approval, Learner, experience_id
from dilu.learning.log import EPISODES_DIR, LOG_NAME, read_learning_log
from dilu.learning.records import AddedMemory, LearningEpisode, LearningMode, LearningReport
from dilu.learning.success import SuccessSampler, absent_vehicles

__all__ = [
    "EPISODES_DIR",
    "LOG_NAME",
    "AddedMemory",
    "Approval",
    "Learner",
    "LearningEpisode",
    "LearningMode",
    "LearningReport",
    "SuccessSampler",
    "absent_vehicles",
    "experience_id",
    "read_learning_log",
]
