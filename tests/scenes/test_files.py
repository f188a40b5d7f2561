"""Files are written whole or not at all (scenes.files), whoever writes them."""
import stat
import threading

import numpy as np
import pytest

from scenes.files import replaced_atomically, write_bytes_atomic, write_text_atomic


def test_concurrent_writers_of_one_file_do_not_collide(tmp_path):
    """Two generators growing one dataset both write class_names.txt: with one shared temporary
    name, one writer's rename took the other's file away."""
    target = tmp_path / "class_names.txt"
    payloads = [bytes([65 + k]) * 100_000 for k in range(4)]
    errors = []

    def writer(data):
        try:
            for _ in range(30):
                write_bytes_atomic(target, data)
        except OSError as err:
            errors.append(err)

    threads = [threading.Thread(target=writer, args=(d,)) for d in payloads]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert target.read_bytes() in payloads  # one writer's whole file, never a mixture
    assert [p.name for p in tmp_path.iterdir()] == ["class_names.txt"]


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "summary.json"
    write_text_atomic(target, "old\n")
    with pytest.raises(RuntimeError, match="interrupted"):
        with replaced_atomically(target) as tmp:
            tmp.write_text("half of the new")
            raise RuntimeError("interrupted")
    assert target.read_text() == "old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["summary.json"]


def test_the_temporary_keeps_the_suffix_so_numpy_writes_where_it_is_told(tmp_path):
    """np.savez appends .npz to a name without it: the rename would then find no file."""
    target = tmp_path / "frame_0000.npz"
    with replaced_atomically(target) as tmp:
        assert tmp.parent == tmp_path and tmp.suffix == ".npz" and tmp != target
        np.savez_compressed(tmp, a=np.arange(5))
    with np.load(target) as data:
        assert data["a"].tolist() == [0, 1, 2, 3, 4]
    assert [p.name for p in tmp_path.iterdir()] == ["frame_0000.npz"]


def test_written_files_are_readable_by_all_and_text_is_utf8(tmp_path):
    target = tmp_path / "report.md"
    write_text_atomic(target, "mPQ ± 0.5\n")
    assert target.read_bytes() == "mPQ ± 0.5\n".encode("utf-8")
    assert stat.S_IMODE(target.stat().st_mode) == 0o644


def test_a_missing_folder_is_an_error_not_a_silent_skip(tmp_path):
    with pytest.raises(FileNotFoundError):
        write_text_atomic(tmp_path / "absent" / "x.txt", "x")


HOLD = ("import sys, time\n"
        "from scenes.files import folder_lock\n"
        "with folder_lock(sys.argv[1]):\n"
        "    print('held', flush=True)\n"
        "    time.sleep(60)\n")


def _holder(folder):
    import subprocess
    import sys
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(folder)], stdout=subprocess.PIPE,
                            text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_locked_folder_is_refused_naming_its_holder_until_the_holder_is_killed(tmp_path):
    from scenes.files import FolderLocked, folder_lock
    proc = _holder(tmp_path)
    try:
        with pytest.raises(FolderLocked, match=rf"in use by process {proc.pid} on "):
            with folder_lock(tmp_path):
                pass
    finally:
        proc.kill()
        proc.wait(timeout=10)
    # The killed holder's lock went with it: taken over at once.
    with folder_lock(tmp_path):
        pass
    with folder_lock(tmp_path):  # and released on leaving the block
        pass


def test_a_training_run_folder_in_use_is_refused(tmp_path, capsys):
    from perception.synthetic import write_toy_dataset
    from perception.train import main
    data = tmp_path / "data"  # a dataset there: the folder's lock is what refuses the run
    write_toy_dataset(data, n_piles=1, frames_per_pile=1, n_fg=2, seed=0, objects=(1, 1))
    out = tmp_path / "run"
    out.mkdir()
    proc = _holder(out)
    try:
        assert main(["--data", str(data), "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"in use by process {proc.pid}" in err
    finally:
        proc.kill()
        proc.wait(timeout=10)
