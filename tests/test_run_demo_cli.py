"""run_demo.py's refusals of bad input: exit status 2, one line on stderr naming the problem and
what is valid, and nothing written."""
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run_demo.py lives at the root, outside the packages
import run_demo  # noqa: E402
from scenes.cli import Terminated  # noqa: E402


@pytest.mark.parametrize("argv, expected", [
    (["target", "--object", "blue_thing"], "unknown object 'blue_thing'; valid names: avery_binder"),
    (["target"], "--object"),
    (["random", "--objects", "0"], "--objects must lie in 1..23"),
    (["random", "--objects", "24"], "--objects must lie in 1..23"),
    (["random", "--strategy", "greedy"], "unknown strategy 'greedy'; valid: support, occlusion, naive"),
    (["random", "--cups", "large,medium"], "--cups takes distinct names of large, small"),
    (["stats", "--task", "random", "--episodes", "2", "--cups", "small"],
     "--cups takes distinct names of large, small joined by commas, large among them; got small"),
    (["random", "--perception", "magic"], "unknown perception 'magic'; valid: oracle, learned"),
    (["random", "--seed", "x"], "invalid int value: 'x'"),
    (["random", "--faults", "depth_nois=0.002"],
     "--faults: unknown fault 'depth_nois'; valid: depth_noise, depth_holes, extrinsics_mm"),
    (["stats", "--task", "random", "--episodes", "2", "--faults", "vacuum_scale=0"],
     "--faults: fault vacuum_scale must lie in 0.1..10"),
    (["random", "--seed", "-5"], "--seed must be a non-negative integer, got -5"),
    (["stats", "--task", "random", "--episodes", "2", "--seed", "-5"],
     "--seed must be a non-negative integer, got -5"),
    (["random", "--perception", "oracle", "--checkpoint", "m.pt"],
     "--checkpoint goes with --perception learned only"),
    (["random", "--perception", "oracle", "--complete"],
     "--complete goes with --perception learned only"),
    (["random", "--perception", "learned", "--checkpoint", "/nonexistent/m.pt"],
     "/nonexistent/m.pt: no such checkpoint file"),
    (["stats", "--task", "sort", "--episodes", "2"], "unknown task 'sort'; valid: random, target"),
    (["stats", "--task", "target", "--episodes", "2"], "the target task needs --object NAME"),
    (["stats", "--task", "random", "--object", "green_book", "--episodes", "2"], "--task target"),
    (["stats", "--task", "random", "--episodes", "0"], "--episodes must be at least 1"),
    (["stats", "--task", "random", "--episodes", "2", "--workers", "0"], "--workers must be at least 1"),
    (["stats", "--task", "random", "--episodes", "2", "--strategy", "occlusion,occlusion"], "distinct"),
    (["stats", "--task", "random"], "--episodes"),
    (["random", "--video", "episode.avi"], "--video episode.avi: give a file name ending in .mp4"),
    (["random", "--gui-hold", "3"], "--gui-hold takes seconds (0 or more) and goes with --gui"),
    (["random", "--video", "run_demo.py/e.mp4"], "--video run_demo.py/e.mp4: run_demo.py is not a folder"),
    (["stats", "--task", "random", "--episodes", "2", "--video-episodes", "-1"],
     "--video-episodes must be 0 or more, got -1"),
    (["stats", "--task", "random", "--episodes", "2", "--save-dataset", "run_demo.py"],
     "--save-dataset run_demo.py is not a folder"),
    (["stats", "--task", "random", "--episodes", "2", "--backend", "slurm"],
     "unknown backend 'slurm'; valid: local, ray"),
    (["stats", "--task", "random", "--episodes", "2", "--address", "auto"],
     "--address goes with --backend ray"),
    ([], "required"),
])
def test_bad_input_exits_2_with_one_line(argv, expected, capsys, tmp_path):
    code = run_demo.main(argv + (["--out", str(tmp_path / "o")] if argv and argv[0] == "stats" else []))
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("run_demo.py: error: ")
    assert expected in err
    assert not (tmp_path / "o").exists()


def test_a_folder_holding_another_run_is_refused(tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    (out / "attempts.jsonl").write_text("")
    assert run_demo.main(["stats", "--task", "random", "--episodes", "1", "--out", str(out)]) == 2
    assert "--resume" in capsys.readouterr().err
    # the demo takes no --resume, and does not suggest it
    assert run_demo.main(["random", "--perception", "oracle", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "already holds a run: choose another --out" in err and "--resume" not in err
    (out / "run.json").write_text('{"config": {"task": "random", "episodes": 1, "seed": 0, '
                                  '"n_objects": 8, "strategy": "naive", "perception": "oracle", '
                                  '"target": null}}')
    assert run_demo.main(["stats", "--task", "random", "--episodes", "1", "--out", str(out),
                          "--perception", "oracle", "--resume"]) == 2
    # a run recorded before the cup's inner lip used the outer one alone, and before the
    # pipelined look, one look at a time
    assert "other settings (strategy, cups, pipelined)" in capsys.readouterr().err
    # a run recorded before the last resort was a setting is one without it
    assert run_demo.main(["stats", "--task", "random", "--episodes", "1", "--out", str(out),
                          "--perception", "oracle", "--strategy", "naive", "--last-resort",
                          "--cups", "large", "--no-pipeline", "--resume"]) == 2
    assert "other settings (last_resort)" in capsys.readouterr().err
    # and one recorded before the completion of the masks was a setting, one without it
    (out / "run.json").write_text('{"config": {"task": "random", "episodes": 1, "seed": 0, '
                                  '"n_objects": 8, "strategy": "occlusion", '
                                  '"perception": "learned", "target": null}}')
    assert run_demo.main(["stats", "--task", "random", "--episodes", "1", "--out", str(out),
                          "--complete", "--strategy", "occlusion", "--cups", "large",
                          "--no-pipeline", "--resume"]) == 2
    assert "other settings (complete)" in capsys.readouterr().err


def test_the_process_exits_2_before_the_simulator_loads():
    proc = subprocess.run([sys.executable, "run_demo.py", "target", "--object", "nothing"],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "valid names" in proc.stderr
    assert proc.stdout == ""


def test_a_corrupt_checkpoint_is_refused_in_one_line(tmp_path, capsys):
    bad = tmp_path / "model.pt"
    bad.write_bytes(b"not a checkpoint")
    assert run_demo.main(["random", "--perception", "learned", "--checkpoint", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(bad) in err


@pytest.mark.parametrize("stop, code, said", [(KeyboardInterrupt, 130, "interrupted"),
                                               (Terminated, 143, "stopped (SIGTERM)")])
def test_an_interrupted_run_says_how_to_continue_it(tmp_path, capsys, monkeypatch, stop, code,
                                                   said):
    import picker.trials

    def interrupted(*args, **kwargs):
        raise stop

    monkeypatch.setattr(picker.trials, "run_trials", interrupted)
    monkeypatch.setattr(run_demo, "run_trials", interrupted)
    exit_code = run_demo.main(["stats", "--task", "random", "--episodes", "2", "--perception",
                               "oracle", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert exit_code == code and len(err.splitlines()) == 1
    assert err == (f"run_demo.py: {said}; the finished episodes are kept in {tmp_path / 'o'}: "
                   "the same command with --resume runs the others")


def test_an_out_that_is_a_file_or_cannot_be_written_is_refused(tmp_path, capsys):
    a_file = tmp_path / "records.txt"
    a_file.write_text("not a folder")
    argv = ["stats", "--task", "random", "--episodes", "1", "--perception", "oracle", "--out"]
    assert run_demo.main(argv + [str(a_file)]) == 2
    assert capsys.readouterr().err.strip() == (f"run_demo.py: error: --out {a_file} is a file, "
                                               "not a folder: choose a folder for the records")
    assert a_file.read_text() == "not a folder"
    under_a_file = a_file / "run"
    assert run_demo.main(argv + [str(under_a_file)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"run_demo.py: error: --out {under_a_file} cannot be written (")
    assert len(err.splitlines()) == 1


def test_gui_without_a_display_is_refused_at_once(monkeypatch, capsys):
    import sys
    import time
    if not sys.platform.startswith("linux"):
        pytest.skip("the display check is X11's")
    monkeypatch.delenv("DISPLAY", raising=False)
    t0 = time.monotonic()
    assert run_demo.main(["random", "--perception", "oracle", "--gui"]) == 2
    assert time.monotonic() - t0 < 2.0
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--gui needs a display" in err


@pytest.mark.skipif(shutil.which("xvfb-run") is None, reason="needs Xvfb (apt install xvfb)")
def test_the_gui_runs_an_episode_under_a_virtual_display_and_closes_when_told(tmp_path):
    proc = subprocess.run(
        ["xvfb-run", "-a", "-s", "-screen 0 1024x768x24", sys.executable, "run_demo.py",
         "random", "--seed", "0", "--objects", "1", "--perception", "oracle", "--gui",
         "--gui-hold", "0.2"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "episode completed: 1 of 1 objects picked" in proc.stdout
