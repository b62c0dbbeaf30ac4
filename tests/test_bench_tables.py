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


def test_warp_line_profile_maps_generated_lines_to_python_statements():
    from bench.warp_line_profile import _python_line

    src = ["// /repo/physics/_kernels.py:58",
           "static void f() {",
           "    // M = M + m * J <L 107>",
           "    var_1 = wp::mul(var_0, var_2);",
           "}",
           "// /repo/dgps/lqg/_sweep_kernels.py:120",
           "static int g() {",
           "    // Q = Q + w * S <L 139>",
           "    var_3 = wp::add(var_4, var_5);",
           "}",
           "static void kernel_forward() {",  # the kernel: no file header
           "    // V = V - P <L 160>",
           "    var_6 = wp::sub(var_7, var_8);"]
    assert _python_line(src, 4, "k.py") == ("_kernels.py:107", "M = M + m * J")
    assert _python_line(src, 9, "k.py") == ("_sweep_kernels.py:139", "Q = Q + w * S")
    assert _python_line(src, 13, "k.py") == ("k.py:160", "V = V - P")
    assert _python_line(src, 2) == (None, "(no Python line)")


def test_sweep_ab_loads_a_renamed_copy_and_rejects_other_files(tmp_path):
    from bench.sweep_ab import SOURCE, _load_variant

    build = _load_variant(SOURCE, "vtest", str(tmp_path))
    k = build(4, 2, 1)
    assert k.module.name.startswith("vtest_dgps_lqg_sweep_x4_u2_r1")
    other = tmp_path / "other.py"
    other.write_text("x = 1\n")
    with pytest.raises(ValueError, match="a copy of dgps/lqg/_sweep_kernels.py"):
        _load_variant(str(other), "vbad", str(tmp_path))
