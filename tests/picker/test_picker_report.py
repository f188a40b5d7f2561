"""report.md and its figures over stand-in runs: the table carries the summary's figures, the
figures are real PNGs, and a decision frame round-trips through the run folder."""
import numpy as np

from picker.occlusion import OcclusionGraph
from picker.report import (by_object, cleared_by_burial, contact_sheet, draw_frame, frame_figure, pack_frame,
                           success_by_occlusion, write_report)
from picker.trials import TrialConfig, run_trials
from test_picker_occlusion import paint

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def framed_episode(config, index, seed, emit):
    inst = paint((48, 64), [(5, 5, 40, 40), (20, 20, 45, 60)])
    graph = OcclusionGraph(inst)
    rgb = np.full((48, 64, 3), 128, np.uint8)
    outcomes = ["success", "success", "double_pick"] if config.strategy == "naive" else ["success"] * 2
    for k, outcome in enumerate(outcomes):
        emit({"attempt": k, "outcome": outcome, "detail": "", "object": "obj1",
              "occluded_ratio": 0.0, "true_occluded_ratio": [0.05, 0.6, 0.35][k],
              "plan_ms": 3.0, "motion_s": 5.0, "compute_s": 0.2,
              "frame": pack_frame(rgb, inst, graph, 1, f"episode {index}")})
    return {"status": "completed", "completed": True, "objects": ["obj1"], "left_objects": []}


def test_report_side_by_side(tmp_path):
    occl = run_trials(TrialConfig(episodes=2, seed=3), tmp_path / "occlusion", framed_episode)
    naive = run_trials(TrialConfig(episodes=2, seed=3, strategy="naive"), tmp_path / "naive",
                       framed_episode)
    assert (tmp_path / "occlusion" / "frames" / "ep0000_att00.npz").exists()
    path = write_report({"occlusion": tmp_path / "occlusion", "naive": tmp_path / "naive"},
                        tmp_path)
    text = path.read_text()
    # two piles each: too few for the floors to be judged, which the report says
    assert "| attempts | 4 | 6 |" in text
    assert "| attempt success rate | 100.0% | 66.7% |" in text
    assert "Floors are judged on runs of 200 piles or more; not on occlusion, naive (2 piles)" in text
    assert "| double_pick | 0 | 2 |" in text
    assert naive["failures"]["double_pick"] == 2 and occl["successes"] == 4
    assert "| obj1 | 2 | 6 | 66.7% | double_pick 2 | 0 |" in text  # naive's by-object row
    for png in ["outcomes.png", "success_vs_occlusion.png", "by_object.png"] + \
            [l.split("(")[1].rstrip(")") for l in text.splitlines() if l.startswith("![frame")]:
        assert (tmp_path / png).read_bytes()[:8] == PNG_MAGIC
    assert "Decision frames" in text
    _check_html(tmp_path / "report.html", n_images=text.count("!["))


def _check_html(path, n_images):
    """report.html: well-formed, its tables there, every image embedded (the page stands
    alone), and every link to a file that exists."""
    from html.parser import HTMLParser

    class Page(HTMLParser):
        def __init__(self):
            super().__init__()
            self.open, self.images, self.links, self.tables = [], [], [], 0

        def handle_starttag(self, tag, attrs):
            a = dict(attrs)
            if tag not in ("img", "meta", "br", "hr"):
                self.open.append(tag)
            self.tables += tag == "table"
            if tag == "img":
                self.images.append(a["src"])
            if tag == "a" and "href" in a:
                self.links.append(a["href"])

        def handle_endtag(self, tag):
            if tag in ("img", "meta", "br", "hr"):  # void: `<img ... />` ends itself
                return
            assert self.open and self.open.pop() == tag, f"</{tag}> out of place"

    page = Page()
    page.feed(path.read_text())
    assert page.open == [] and page.tables >= 2
    assert len(page.images) == n_images
    assert all(src.startswith("data:image/png;base64,") for src in page.images)
    assert all((path.parent / href).exists() for href in page.links if "://" not in href)


def test_floors_are_marked_on_runs_of_200_piles_or_more():
    from picker.report import _floor_cell
    floors = {"success_rate": {"value": 0.95, "bound": 0.99, "met": False},
              "attempts": {"value": 1500, "bound": 100, "met": True}}
    assert _floor_cell({"episodes": 200, "floors": floors}, "success_rate") == " ✗"
    assert _floor_cell({"episodes": 200, "floors": floors}, "attempts") == " ✓"
    assert _floor_cell({"episodes": 199, "floors": floors}, "success_rate") == ""


def test_success_bins_count_by_true_occlusion():
    attempts = [{"outcome": "success", "true_occluded_ratio": 0.0},
                {"outcome": "collision", "true_occluded_ratio": 0.05},
                {"outcome": "success", "true_occluded_ratio": 0.95},
                {"outcome": "success", "true_occluded_ratio": None}]
    rows = success_by_occlusion(attempts)
    assert (rows[0]["attempts"], rows[0]["successes"]) == (2, 1)
    assert rows[-1]["attempts"] == 1 and rows[-1]["success_rate"] == 1.0
    assert sum(r["attempts"] for r in rows) == 3


def test_by_object_counts_piles_attempts_failures_and_what_was_left():
    episodes = [{"objects": ["book", "box", "can"], "left_objects": ["can"]},
                {"objects": ["book", "box"], "left_objects": []},
                {"objects": ["box"], "left_objects": ["box"]}]
    attempts = [{"object": "book", "outcome": "success"},
                {"object": "book", "outcome": "double_pick"},
                {"object": "book", "outcome": "success"},
                {"object": "box", "outcome": "success"},
                {"object": "box", "outcome": "success"},
                {"object": "can", "outcome": "grasp_failed"},
                {"object": "can", "outcome": "grasp_failed"}]
    rows = {r["object"]: r for r in by_object(attempts, episodes)}
    assert [r["object"] for r in by_object(attempts, episodes)] == ["can", "book", "box"]
    assert (rows["can"]["piles"], rows["can"]["attempts"], rows["can"]["left"]) == (1, 2, 1)
    assert rows["can"]["success_rate"] == 0.0 and rows["can"]["failures"] == {"grasp_failed": 2}
    assert rows["book"]["success_rate"] == 2 / 3 and rows["book"]["failures"] == {"double_pick": 1}
    assert (rows["box"]["piles"], rows["box"]["successes"], rows["box"]["left"]) == (3, 2, 1)


def test_objects_cleared_count_by_how_buried_they_began():
    episodes = [{"start_occluded": [0.0, 0.05, 0.6, None],
                 "ended_in": ["destination_bin", "source_bin", "destination_bin", None]},
                {"start_occluded": [0.95, 0.2], "ended_in": ["cardboard_box", None]},
                {"objects": ["old record, without them"]}]
    rows = cleared_by_burial(episodes)
    assert [(r["objects"], r["cleared"]) for r in rows] == [(2, 1), (1, 0), (0, 0), (1, 1),
                                                            (1, 1)]
    assert rows[0]["cleared_rate"] == 0.5 and rows[2]["cleared_rate"] is None


def test_frame_masks_survive_packing(tmp_path):
    inst = paint((7, 13), [(0, 0, 7, 9), (2, 4, 7, 13)])  # a width that is not a multiple of 8
    frame = pack_frame(np.zeros((7, 13, 3), np.uint8), inst, OcclusionGraph(inst), 1, "t")
    vis = np.unpackbits(frame["visible"], axis=-1, count=13).astype(bool)
    assert np.array_equal(vis[0], inst[0].visible) and np.array_equal(vis[1], inst[1].visible)
    assert frame["edges"].tolist() == [[1, 0]]
    draw_frame(frame, tmp_path / "f.png")
    assert (tmp_path / "f.png").read_bytes()[:8] == PNG_MAGIC


def test_a_decision_frame_names_the_objects_and_marks_the_suction_point(tmp_path):
    import matplotlib.pyplot as plt
    inst = paint((48, 64), [(5, 5, 40, 40), (20, 20, 45, 60)])
    names = [i.name for i in inst]
    frame = pack_frame(np.full((48, 64, 3), 90, np.uint8), inst, OcclusionGraph(inst), 1,
                       "attempt 0", suction=((30, 40), (12, 44)))
    fig = frame_figure(frame)
    ax = fig.axes[0]
    texts = [t.get_text() for t in ax.texts]
    assert f"0 {names[0]}" in texts and f"1 {names[1]}" in texts
    marks = [line for line in ax.lines if line.get_marker() == "x"]
    assert len(marks) == 1 and marks[0].get_xydata().tolist() == [[40.0, 30.0]]  # (col, row)
    approach = [a for a in ax.texts if getattr(a, "xy", None) == (40, 30)]
    assert approach and approach[0].xyann == (44, 12)  # drawn from back along the approach
    # the seen part of both instances outlined, the hidden part of the lower one dashed
    dashed = [c for c in ax.collections if "dashed" in str(c.get_linestyle())
              or any(ls[1] is not None for ls in c.get_linestyle())]
    assert len(ax.collections) == 3 and len(dashed) == 1
    plt.close(fig)
    contact_sheet([(frame, "one"), (frame, "two"), (frame, "three")], tmp_path / "s.png",
                  columns=2)
    assert (tmp_path / "s.png").read_bytes()[:8] == PNG_MAGIC
