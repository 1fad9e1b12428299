"""nullguard's evaluation: reproduce the paper and measure detection quality.

`reproduce` (the paper scenario, Fig. 3-7, a side-by-side results table) and `evaluate` (a
seeded, resumable campaign of random scenarios: ROC / AUC, P_D at fixed false-alarm rates,
delays, P_D versus predicted null-space SNR, AUC bootstrap intervals), and the sweep
(`evaluation.sweep`: P(detect) of the paper's collisions against the sensor error, beside
`evaluation.oracle`, matched filters told each collision's shape: what the data allow).
Scoring conventions: `evaluation.metrics`;
rules and calibration: `evaluation.common`. Importing this package loads neither PyBullet
nor matplotlib (the functions do, when called).
"""

from .campaign import aggregate, evaluate, run_one
from .common import RULE_LABELS, RULES
from .metrics import Outcome, alarm_onsets, auc, outcome, peaks, roc
from .reproduce import markdown_table, reproduce, run_level

__all__ = [
    "RULES",
    "RULE_LABELS",
    "Outcome",
    "aggregate",
    "alarm_onsets",
    "auc",
    "evaluate",
    "markdown_table",
    "outcome",
    "peaks",
    "reproduce",
    "roc",
    "run_level",
    "run_one",
]
