"""Every command line's refusal of bad input: one line on stderr naming the problem (and what is
valid), exit status 2, and no output folder left behind to block a rerun. run_demo.py's own
table is in test_run_demo_cli.py, scenes.view's in scenes/test_view.py."""
import importlib

import pytest

CASES = [
    ("scenes.generate", ["--out", "{out}"], "the following arguments are required: --piles"),
    ("scenes.generate", ["--out", "{out}", "--piles", "0"], "--piles must be at least 1, got 0"),
    ("scenes.generate", ["--out", "{out}", "--piles", "2", "--seed", "-1"], "non-negative"),
    ("scenes.generate", ["--out", "{out}", "--piles", "2", "--objects", "99"],
     "--objects must be in 1..40"),
    ("scenes.generate", ["--out", "{file}", "--piles", "2"], "is not a writable folder"),
    ("scenes.generate", ["--out", "{out}", "--piles", "2", "--backend", "slurm"],
     "unknown backend 'slurm'; valid: local, ray"),
    ("scenes.benchmark", ["--bogus"], "unrecognized arguments: --bogus"),
    ("perception.train", ["--data", "{missing}", "--out", "{out}"], "no class_names.txt"),
    ("perception.train", ["--data", "{missing}", "--out", "{out}", "--iters", "0"],
     "--iters must be >= 1"),
    ("perception.train", ["--data", "{missing}"], "required: --out"),
    ("perception.train", ["--coco", "{file}", "--out", "{out}"],
     "--coco takes a COCO annotations file (.json)"),
    ("perception.train", ["--data", "{missing}", "--coco", "{missing}.json", "--out", "{out}"],
     "one of the two"),
    ("perception.train", ["--coco", "{missing}.json", "--out", "{out}"],
     "no such annotations file"),
    ("perception.evaluate", ["--data", "{missing}"], "no class_names.txt"),
    ("perception.evaluate", ["--coco", "{missing}.json"], "no such annotations file"),
    ("perception.coco", ["--data", "{missing}", "--out", "{out}"], "no class_names.txt"),
    ("perception.benchmark", ["--data", "{missing}"], "no such dataset directory"),
    ("motion.benchmark", ["--bogus"], "unrecognized arguments: --bogus"),
    ("picker.benchmark", ["--piles", "0"], "--piles and --repeats must be >= 1"),
    ("picker.faults", ["--episodes", "0", "--out", "{out}"], "--episodes must be at least 1"),
    ("picker.faults", ["--episodes", "2", "--workers", "0", "--out", "{out}"],
     "--workers must be at least 1"),
    ("picker.faults", ["--episodes", "2", "--faults", "bogus=1", "--out", "{out}"],
     "unknown fault 'bogus'; valid: depth_noise"),
    ("picker.singles", ["--drops", "0", "--out", "{out}"], "--drops must be at least 1"),
    ("picker.singles", ["--drops", "2", "--seed", "-3", "--out", "{out}"],
     "--seed must be a non-negative integer, got -3"),
    ("picker.singles", ["--drops", "2", "--objects", "blue_thing", "--out", "{out}"],
     "unknown object 'blue_thing'; valid names: avery_binder"),
    ("picker.soak", ["--episodes", "0", "--out", "{out}"], "--episodes must be at least 1"),
    ("picker.soak", ["--workers", "0", "--out", "{out}"], "--workers must be at least 1"),
    ("picker.soak", ["--check", "--out", "{missing}"], "holds no run (run.json is missing)"),
    ("tools.compare", [], "the following arguments are required: base, other"),
]


@pytest.mark.parametrize("module, argv, expected", CASES,
                         ids=[f"{m}:{' '.join(a)}" for m, a, _ in CASES])
def test_bad_input_is_one_line_and_exit_2(module, argv, expected, tmp_path, capsys):
    paths = {"out": tmp_path / "out", "missing": tmp_path / "missing",
             "file": tmp_path / "a_file"}
    paths["file"].write_text("not a folder\n")
    args = [a.format(**paths) for a in argv]
    main = importlib.import_module(module).main
    try:
        code = main(args)
    except SystemExit as e:  # argparse's refusals exit from inside main
        code = e.code
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and "error: " in err, err
    assert expected in err
    assert not paths["out"].exists() and not paths["missing"].exists()
