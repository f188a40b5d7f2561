"""run_demo.py end to end in the simulated cell, on short episodes: the target demo, the trial
statistics of both strategies with their report, and a target missing from the scene."""
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import run_demo  # noqa: E402


def test_target_demo_removes_the_obstacle_then_boxes_the_book(tmp_path, capsys):
    # Seed 0 with two objects: robots_everywhere lies on two thirds of the composition book.
    code = run_demo.main(["target", "--object", "green_book", "--objects", "2", "--seed", "0",
                          "--perception", "oracle", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert code == 0
    attempts = [json.loads(l) for l in (tmp_path / "attempts.jsonl").read_text().splitlines()]
    assert [(a["object"], a["destination"], a["outcome"]) for a in attempts] == [
        ("robots_everywhere", "destination_bin", "success"),
        ("composition_book", "cardboard_box", "success")]
    assert "#1  composition_book" in out and "cardboard_box" in out
    episode = json.loads((tmp_path / "episodes.jsonl").read_text())
    assert episode["status"] == "completed" and episode["min_obstacles"] == 1
    assert episode["picks_to_target"] == 2
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["target_success_rate"] == 1.0 and summary["mean_picks_to_target"] == 2.0
    assert summary["picks_per_hour"] > 0 and summary["mean_plan_ms"] > 0


def test_the_demo_sees_through_the_shipped_model_by_default(tmp_path, capsys):
    # The same pile as above, with nothing but the camera's image to go on.
    code = run_demo.main(["target", "--object", "green_book", "--objects", "2", "--seed", "0",
                          "--out", str(tmp_path)])
    assert code == 0
    from perception.shipped import ROBOT_COMPLETES, SHIPPED_CHECKPOINT
    config = json.loads((tmp_path / "run.json").read_text())["config"]
    assert config["perception"] == "learned"
    assert Path(config["checkpoint"]).resolve() == SHIPPED_CHECKPOINT.resolve()
    assert config["complete"] is ROBOT_COMPLETES  # its masks completed, as the robot's are
    attempts = [json.loads(l) for l in (tmp_path / "attempts.jsonl").read_text().splitlines()]
    assert [(a["object"], a["outcome"]) for a in attempts][-1] == ("composition_book", "success")
    assert all(a["perception_ms"] > 0 for a in attempts)
    episode = json.loads((tmp_path / "episodes.jsonl").read_text())
    assert episode["status"] == "completed"


def test_stats_of_two_strategies_on_the_same_seeds_with_a_report(tmp_path, capsys):
    argv = ["stats", "--task", "random", "--objects", "3", "--episodes", "1", "--seed", "1",
            "--strategy", "occlusion,naive", "--perception", "oracle", "--out", str(tmp_path),
            "--json"]
    assert run_demo.main(argv) == 0
    summaries = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(summaries) == {"occlusion", "naive"}
    objects = []
    for strategy in ("occlusion", "naive"):
        s = summaries[strategy]
        assert s["strategy"] == strategy and s["episodes"] == 1 and s["attempts"] >= 1
        ep = json.loads((tmp_path / strategy / "episodes.jsonl").read_text())
        objects.append(ep["objects"])
        assert (tmp_path / strategy / "report.md").exists()
    assert objects[0] == objects[1]  # the same piles
    report = (tmp_path / "report.md").read_text()
    assert "occlusion (`occlusion`)" in report and "naive (`naive`)" in report
    assert (tmp_path / "outcomes.png").exists()
    # Resuming a finished run runs nothing and changes no record.
    before = (tmp_path / "naive" / "attempts.jsonl").read_text()
    assert run_demo.main(argv + ["--resume"]) == 0
    assert (tmp_path / "naive" / "attempts.jsonl").read_text() == before


def test_a_target_that_fell_out_of_the_pile_is_reported(tmp_path, capsys, monkeypatch):
    from scenes.world import World
    spawn = World.spawn_pile

    def spawn_and_lose_the_target(self, seed, n_objects=None, object_ids=None, must_include=None):
        pile = spawn(self, seed, n_objects, object_ids, must_include)
        for obj in pile:
            if obj.spec.id == must_include:
                self.remove(obj.instance_id)
        return list(self.objects)

    monkeypatch.setattr(World, "spawn_pile", spawn_and_lose_the_target)
    code = run_demo.main(["target", "--object", "green_book", "--objects", "2"])
    err = capsys.readouterr().err
    assert code == 2
    assert "composition_book is not in the scene" in err and err.count("\n") == 1


def test_trials_draw_the_pile_again_when_the_target_fell_out(tmp_path, capsys, monkeypatch):
    from scenes.world import World
    spawn, calls = World.spawn_pile, []

    def lose_the_target_once(self, seed, n_objects=None, object_ids=None, must_include=None):
        pile = spawn(self, seed, n_objects, object_ids, must_include)
        calls.append(1)
        if len(calls) == 1:
            for obj in pile:
                if obj.spec.id == must_include:
                    self.remove(obj.instance_id)
        return list(self.objects)

    monkeypatch.setattr(World, "spawn_pile", lose_the_target_once)
    assert run_demo.main(["stats", "--task", "target", "--object", "green_book", "--objects", "2",
                          "--episodes", "1", "--out", str(tmp_path)]) == 0
    episode = json.loads((tmp_path / "episodes.jsonl").read_text())
    assert episode["pile_draws"] == 2 and "composition_book" in episode["objects"]
    assert episode["status"] != "target_not_in_scene"


def test_stats_save_the_frames_they_act_on_as_a_dataset(tmp_path, capsys):
    import numpy as np
    from perception.coco import dataset_root
    from perception.data import list_frames, read_class_names
    from scenes.catalog import CLASS_NAMES

    data = tmp_path / "data"
    code = run_demo.main(["stats", "--task", "random", "--episodes", "1", "--seed", "5",
                          "--perception", "oracle", "--out", str(tmp_path / "run"),
                          "--save-dataset", str(data)])
    assert code == 0
    attempts = [json.loads(line) for line in
                (tmp_path / "run" / "attempts.jsonl").read_text().splitlines()]
    frames = list_frames(data)
    # one frame per attempt, each holding the object the attempt went for
    assert len(frames) == len(attempts) and {f.pile for f in frames} == {"pile_000000"}
    assert read_class_names(data) == list(CLASS_NAMES)
    for ref, attempt in zip(frames, sorted(attempts, key=lambda a: a["attempt"])):
        frame = ref.load()
        assert CLASS_NAMES.index(attempt["object"]) in frame["labels"].tolist()
        assert (frame["masks"] == 1).any(axis=(1, 2)).all()  # every instance is seen
    coco = dataset_root(data / "coco" / "annotations.json", data / "coco" / "images")
    back = list_frames(coco)
    assert len(back) == len(frames)
    assert np.array_equal(back[0].load()["img"], frames[0].load()["img"])
    assert "dataset: " in capsys.readouterr().out
