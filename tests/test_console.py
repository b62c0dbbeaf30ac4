"""The console of a run: dgps warnings folded into a count (train.log keeps them), other records
as before, Warp's greeting off."""
import logging
import subprocess
import sys

from dgps.run.console import folded_warnings


def _root_with_console(stream=None, level=logging.WARNING):
    root = logging.getLogger()
    h = logging.StreamHandler(sys.stderr)  # capsys's stderr, as a terminal handler sees it
    h.setLevel(level)
    root.addHandler(h)
    return root, h


def test_dgps_warnings_are_counted_not_printed_and_the_file_keeps_them(tmp_path, capsys):
    root, console = _root_with_console()
    file_h = logging.FileHandler(tmp_path / "train.log")
    root.addHandler(file_h)
    old_level = root.level
    root.setLevel(logging.INFO)
    try:
        with folded_warnings() as warned:
            logging.getLogger("dgps.algo.mdgps").warning("condition 1 infeasible")
            logging.getLogger("dgps.lqg.dual").warning("capped")
            logging.getLogger("dgps.algo.mdgps").info("an info line")
            logging.getLogger("dgps.algo.mdgps").error("a real error")
            logging.getLogger("somelib").warning("a foreign warning")
        assert warned.count == 2
        logging.getLogger("dgps.algo.mdgps").warning("after the run")  # printed again outside
    finally:
        root.removeHandler(console)
        root.removeHandler(file_h)
        file_h.close()
        root.setLevel(old_level)
    shown = capsys.readouterr().err
    assert "infeasible" not in shown and "capped" not in shown and "an info line" not in shown
    assert "a real error" in shown and "a foreign warning" in shown and "after the run" in shown
    log = (tmp_path / "train.log").read_text()
    assert "condition 1 infeasible" in log and "capped" in log and "an info line" in log


def test_unfolded_keeps_every_warning(capsys):
    root, console = _root_with_console()
    try:
        with folded_warnings(fold=False) as warned:
            logging.getLogger("dgps.algo.mdgps").warning("shown")
        assert warned.count == 0
    finally:
        root.removeHandler(console)
    assert "shown" in capsys.readouterr().err


def test_warp_greeting_is_off():
    code = ("from dgps.run.console import quiet_warp; quiet_warp(); import warp; warp.init(); "
            "print('ok')")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0 and "ok" in p.stdout
    assert "initialized" not in p.stdout + p.stderr
