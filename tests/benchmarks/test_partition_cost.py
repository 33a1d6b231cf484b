"""The partition cost benchmark: one line per option, timed side by side against today's loss."""

from __future__ import annotations

import json

from benchmarks import partition_cost


def test_every_option_is_timed_against_today(capsys) -> None:
    partition_cost.main(["--agents", "3", "--copies", "1", "--repeats", "2"])
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [row["option"] for row in rows] == [name for name, *_ in partition_cost.VARIANTS]
    today = rows[0]
    assert today["option"] == "gaussian-today" and today["vs_today"] == 1.0
    for row in rows:
        assert row["agents"] == 3 and row["rows"] > 0 and 0 < row["min_s"] <= row["median_s"] <= row["max_s"]
        assert row["vs_today"] > 0
