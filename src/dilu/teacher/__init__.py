"""The rule-based expert ("teacher"): it forecasts, judges, drives and explains, with no LLM.

`TeacherDriver` drives (`decide`), judges (`assess`, `caution`) and writes reasoning
(`explain`) under one frozen `TeacherParams`; the modules hold its parts: `forecast`
(kinematics), `judge` (measuring an action, and the `SafetyCheck` / `SafetyJudge`
protocols the safety guard and the reflectors depend on), `wording` (its reasoning
styles) and `driver` (the rules that choose).
"""

from __future__ import annotations

from dilu.teacher.driver import TeacherDriver
from dilu.teacher.judge import Caution, SafetyAssessment, SafetyCheck, SafetyJudge
from dilu.teacher.params import TeacherParams
from dilu.teacher.wording import REASONING_STYLES, ReasoningStyle

__all__ = [
    "REASONING_STYLES",
    "Caution",
    "ReasoningStyle",
    "SafetyAssessment",
    "SafetyCheck",
    "SafetyJudge",
    "TeacherDriver",
    "TeacherParams",
]
