"""bench.iteration's side-by-side mode reads the per-phase table that any revision prints."""
import pytest

from bench.iteration import _parse_table

OLD = """# bench.iteration: task=planar3 ...
phase             first iter [s]  median later [s]   share
sampling                   0.473             0.371    8.6%
dual_solve                 0.856             0.817   19.0%
total                     10.336             4.292    100%
"""
PIPELINED = """phase             first iter [s]  median later [s]   share
sampling                   0.574             0.000    0.0%
supervised                 3.418             2.128   55.2%
background_wait            0.000             0.000    0.0%
sampling*                  0.000             0.896
total                     10.421             3.852    100%
* ran in the pipeline thread ...
"""


def test_parse_table_reads_the_median_column_of_both_formats():
    assert _parse_table(OLD) == {"sampling": 0.371, "dual_solve": 0.817, "total": 4.292}
    got = _parse_table(PIPELINED)
    assert got["sampling*"] == 0.896 and got["sampling"] == 0.0 and got["total"] == 3.852
    assert "* ran" not in got


def test_parse_table_without_a_table_raises_with_the_output():
    with pytest.raises(RuntimeError, match="no table") as e:
        _parse_table("Traceback (most recent call last): boom")
    assert "boom" in str(e.value)
