"""docs/scenarios.md against the simulator: its example loads, runs and records what the doc
says (the overlapping collisions' ground truth), and every field its table names exists."""

from __future__ import annotations

import re
import typing
from pathlib import Path

import numpy as np
import pytest

from sim.runner import run_scenario
from sim.scenario import Scenario, load_scenario

pytestmark = pytest.mark.parallel  # offline: scripts/test.sh runs it on every core

DOC = Path(__file__).resolve().parents[1] / "docs" / "scenarios.md"


def _example(tmp_path: Path) -> Path:
    block = re.search(r"```toml\n(.*?)```", DOC.read_text(), re.S)
    assert block is not None
    path = tmp_path / "my_task.toml"
    path.write_text(block.group(1))
    return path


def test_the_example_runs_and_records_overlaps_as_documented(tmp_path):
    sc = load_scenario(_example(tmp_path))
    assert sc.name == "my_task" and len(sc.collisions) == 2 and sc.wrench.kind == "sinusoid"
    rec = run_scenario(sc.with_changes(duration_s=2.5), seed=0)
    both = (rec.t >= 2.25) & (rec.t < 2.29)  # the two collisions overlap here
    assert both.any()
    assert np.all(rec.active[both] == 0)  # the lowest-numbered one
    np.testing.assert_allclose(rec.F_c[both], np.tile([0.0, 40.0, 0.0], (both.sum(), 1)))
    # tau_c sums both: more than the first's own torque J_cᵀ F_c alone would give
    first = (rec.t >= 2.05) & (rec.t < 2.15)
    assert np.abs(rec.tau_c[both]).max() > 0 and np.abs(rec.tau_c[first]).max() > 0
    assert not np.allclose(rec.tau_c[both][-1], rec.tau_c[first][-1], atol=1.0)


def _fields(annotation) -> dict:
    """The fields of a table's model (`list[CollisionConfig]`: those of one collision)."""
    args = typing.get_args(annotation)
    return getattr(args[0] if args else annotation, "model_fields", {})


def test_every_field_of_the_table_exists():
    text = DOC.read_text().split("## Every table and field", 1)[1].split("\n## ", 1)[0]
    fields = {name: _fields(info.annotation) for name, info in Scenario.model_fields.items()}
    fields[""] = Scenario.model_fields
    table, checked = "", 0
    for row in text.splitlines():
        if not row.startswith("| ") or row.startswith("| table |"):
            continue
        where, names, meaning = (c.strip() for c in row.strip("|").split("|"))
        table = where.strip("`[]") or table
        # a wrench kind's row names its fields in its meaning: `wrench = [...]`, `times = [...]`
        named = re.findall(r"`(\w+) = ", meaning) if names.startswith("`kind = ") else \
            re.findall(r"`(\w+)`", names)
        for n in named:
            assert n in fields[table], (table, n)
        checked += len(named)
    assert checked > 30
