"""``sslang eval``: files and folders, tables, JSON, plots, and bad inputs that must not crash."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from sslang.cli import main
from sslang.metrics import evaluate_paths, pair_paths

WALLS = [
    "make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0",
    "make_wall, id=1, a_x=4.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=3.0, b_z=0.0, height=2.5, thickness=0.0",
    "make_door, id=1000, wall0_id=0, wall1_id=-1, position_x=1.0, position_y=0.0, position_z=1.0, width=0.9, "
    "height=2.0",
    "make_bbox, id=3000, class=chair, position_x=1.0, position_y=1.0, position_z=0.5, angle_z=0.0, scale_x=0.5, "
    "scale_y=0.5, scale_z=1.0",
]
GT = "\n".join(WALLS) + "\n"
SHIFTED = GT.replace("a_x=0.0", "a_x=0.03").replace("b_x=4.0", "b_x=4.03").replace("a_x=4.0", "a_x=4.03")


def run(*args: str) -> object:
    return CliRunner().invoke(main, list(args))


def test_two_files_print_the_tables(tmp_path):
    (tmp_path / "gt.txt").write_text(GT)
    (tmp_path / "pred.txt").write_text(GT)
    r = run("eval", str(tmp_path / "pred.txt"), str(tmp_path / "gt.txt"))
    assert r.exit_code == 0, r.output
    lines = r.output.splitlines()
    assert lines[0].split() == ["Layout", "(1", "scene)", "wall", "door", "mean"]
    assert "F1 @ 5 cm" in r.output and "average F1 (16 thresholds)" in r.output
    assert any(ln.startswith("chair") and ln.split()[1:5] == ["1", "1", "1.000", "1.000"] for ln in lines)


def test_at_reports_a_threshold_outside_the_average(tmp_path):
    # Walls 15 cm off: a miss at 10 cm, a hit at 20 cm, which is not one of the paper's 16 thresholds.
    (tmp_path / "gt.txt").write_text(GT)
    far = GT.replace("a_x=0.0", "a_x=0.15").replace("b_x=4.0", "b_x=4.15").replace("a_x=4.0", "a_x=4.15")
    (tmp_path / "pred.txt").write_text(far)
    args = ("eval", str(tmp_path / "pred.txt"), str(tmp_path / "gt.txt"))
    plain, r = json.loads(run(*args, "--json").stdout), run(*args, "--json", "--at", "20", "--at", "10")
    assert r.exit_code == 0, r.output
    lay = json.loads(r.stdout)["layout"]
    assert lay["classes"]["wall"]["f1_at"] == {"20": 1.0, "10": 0.0}
    assert lay["classes"]["wall"]["avg_f1"] == plain["layout"]["classes"]["wall"]["avg_f1"]  # not averaged in
    assert "f1_at" not in plain["layout"]["classes"]["wall"]
    table = run(*args, "--at", "20").output.splitlines()
    row = next(ln for ln in table if ln.startswith("F1 @ 20 cm"))
    assert row.split()[4] == "1.000"  # the wall column
    assert table.index(row) == next(i for i, ln in enumerate(table) if ln.startswith("F1 @ 10 cm")) + 1
    assert run(*args, "--at", "0").exit_code == 2


@pytest.mark.parametrize("value", ["nan", "inf", "-inf", "NaN"])
def test_at_refuses_a_distance_that_is_not_finite(tmp_path, value):
    (tmp_path / "gt.txt").write_text(GT)
    r = run("eval", str(tmp_path / "gt.txt"), str(tmp_path / "gt.txt"), "--at", value)
    assert r.exit_code == 2 and "--at" in r.output and "F1 @" not in r.output


def _ase(root: Path, scenes: dict[str, str | None]) -> Path:
    for name, text in scenes.items():
        if text is not None:
            (root / name).mkdir(parents=True)
            (root / name / "ase_scene_language.txt").write_text(text)
    return root


def test_folders_pair_by_scene_and_bad_predictions_count_as_empty(tmp_path):
    gt = _ase(tmp_path / "gt", {"0": GT, "1": GT, "2": GT, "3": GT})
    pred = _ase(tmp_path / "pred", {"0": GT, "1": "", "2": "make_wal, id=0\n", "3": None})
    (tmp_path / "pred" / "99.txt").write_text(GT)  # no ground truth
    r = run("eval", str(pred), str(gt), "--json")
    assert r.exit_code == 0, r.output
    data = json.loads(r.stdout)
    assert data["scenes"] == 4
    per = {s["name"]: s for s in data["per_scene"]}
    assert per["0"]["layout_avg_f1"] == 1.0
    assert per["1"]["layout_avg_f1"] == per["2"]["layout_avg_f1"] == per["3"]["layout_avg_f1"] == 0.0
    assert data["layout"]["mean"]["avg_f1"] == pytest.approx(0.25)
    text = " ".join(data["warnings"])
    assert "1: " in text and "prediction empty" in text
    assert "2: prediction: " in text and ":1:1:" in text and "2: " in text  # located, the line skipped
    assert "3: prediction missing" in text and "have no ground truth" in text
    assert "warning:" in r.stderr


def test_flat_prediction_files_pair_with_ase_folders(tmp_path):
    gt = _ase(tmp_path / "gt", {"a": GT, "b": GT})
    (tmp_path / "pred").mkdir()
    (tmp_path / "pred" / "a.txt").write_text(SHIFTED)
    pairs, warnings = pair_paths(tmp_path / "pred", gt)
    assert [(p.name, p.pred is not None) for p in pairs] == [("a", True), ("b", False)] and not warnings
    s = evaluate_paths(tmp_path / "pred", gt).summary()["layout"]
    i2, i5 = s["thresholds"].index(2), s["thresholds"].index(5)
    assert s["classes"]["wall"]["f1"][i5] == 0.5 and s["classes"]["wall"]["f1"][i2] == 0.0


def test_one_scene_folder_is_its_ground_truth_file(tmp_path):
    """`sslang predict scene_0 -o s0.txt` then `sslang eval s0.txt scene_0`: the folder's file is the truth."""
    gt = _ase(tmp_path / "gt", {"scene_0": GT}) / "scene_0"
    (tmp_path / "s0.txt").write_text(SHIFTED)
    pairs, warnings = pair_paths(tmp_path / "s0.txt", gt)
    assert [(p.name, p.pred) for p in pairs] == [("scene_0", tmp_path / "s0.txt")] and not warnings
    (tmp_path / "pred").mkdir()
    (tmp_path / "pred" / "scene_0.txt").write_text(SHIFTED)
    pairs, _ = pair_paths(tmp_path / "pred", gt)
    assert [(p.name, p.pred) for p in pairs] == [("scene_0", tmp_path / "pred" / "scene_0.txt")]


def test_malformed_ground_truth_is_a_located_error(tmp_path):
    (tmp_path / "gt.txt").write_text(GT + "make_door, id=1001, wall0_id=0, wall1_id=-1, position_x=abc\n")
    (tmp_path / "pred.txt").write_text(GT)
    r = run("eval", str(tmp_path / "pred.txt"), str(tmp_path / "gt.txt"))
    assert r.exit_code == 1
    assert f"{tmp_path / 'gt.txt'}:5:" in r.stderr and "Traceback" not in r.output


def test_missing_ground_truth_exits_2(tmp_path):
    (tmp_path / "p.txt").write_text(GT)
    r = run("eval", str(tmp_path / "p.txt"), str(tmp_path / "nothing"))
    assert r.exit_code == 2 and f"{tmp_path / 'nothing'}: no such file or folder" in r.stderr


def test_a_prediction_path_that_cannot_hold_the_predictions_is_an_error(tmp_path):
    """Missing predictions count as empty scene by scene; a PRED that is missing, of the wrong form,
    or without a single one of GT's scenes is a mistake, not a score of 0."""
    gt = _ase(tmp_path / "gt", {"s0": GT, "s1": GT})
    (tmp_path / "gt.txt").write_text(GT)
    (tmp_path / "empty").mkdir()
    r = run("eval", str(tmp_path / "nothing.txt"), str(gt))
    assert r.exit_code == 2 and f"{tmp_path / 'nothing.txt'}: no such file or folder" in r.stderr
    assert run("eval", str(tmp_path / "nothing.txt"), str(tmp_path / "gt.txt")).exit_code == 2
    r = run("eval", str(gt / "s0" / "ase_scene_language.txt"), str(gt))  # a file against a folder of scenes
    assert r.exit_code == 2 and "is a folder of scenes" in r.stderr and "F1" not in r.stdout
    for g in (gt, tmp_path / "gt.txt", gt / "s0"):
        r = run("eval", str(tmp_path / "empty"), str(g))
        assert r.exit_code == 1 and "no prediction for any of the" in r.stderr and "F1" not in r.stdout
    # What stays legitimate: one scene folder against one scene, a flat folder against one scene,
    # a file against one scene folder, and a folder that misses some scenes (with a warning).
    pred = _ase(tmp_path / "pred", {"s0": SHIFTED})
    for p, g in ((pred / "s0", gt / "s0"), (pred, gt / "s0"), (pred / "s0" / "ase_scene_language.txt", gt / "s0")):
        r = run("eval", str(p), str(g), "--json")
        assert r.exit_code == 0, r.output
        assert json.loads(r.stdout)["layout"]["mean"]["avg_f1"] > 0.5 and not json.loads(r.stdout)["warnings"]
    r = run("eval", str(pred), str(gt), "--json")
    assert r.exit_code == 0 and "s1: prediction missing: scored as empty" in r.stderr


def test_lenient_keeps_the_good_lines_of_a_prediction(tmp_path):
    (tmp_path / "gt.txt").write_text(GT)
    (tmp_path / "pred.txt").write_text(GT + "make_wal, id=5\n")
    strict = json.loads(run("eval", str(tmp_path / "pred.txt"), str(tmp_path / "gt.txt"), "--json", "--strict").stdout)
    lenient = json.loads(run("eval", str(tmp_path / "pred.txt"), str(tmp_path / "gt.txt"), "--json").stdout)
    assert strict["layout"]["mean"]["avg_f1"] == 0.0
    assert lenient["layout"]["mean"]["avg_f1"] == 1.0


def test_plots_are_written(tmp_path):
    gt = _ase(tmp_path / "gt", {"s0": GT, "s1": GT})
    pred = _ase(tmp_path / "pred", {"s0": SHIFTED, "s1": GT})
    r = run("eval", str(pred), str(gt), "--plots", str(tmp_path / "fig"), "--max-overlays", "1")
    assert r.exit_code == 0, r.output
    files = sorted(p.name for p in (tmp_path / "fig").iterdir())
    assert files == ["f1_layout.png", "f1_objects.png", "overlay_s0.png"]
    assert all((tmp_path / "fig" / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for f in files)
    # A folder that already holds files is not written into without --force.
    again = run("eval", str(pred), str(gt), "--plots", str(tmp_path / "fig"))
    assert again.exit_code == 1 and "--force" in again.output
    assert run("eval", str(pred), str(gt), "--plots", str(tmp_path / "fig"), "--force").exit_code == 0


def test_fallback_overlay_draws_without_the_renderer(tmp_path, monkeypatch):
    import sys

    from sslang import load_language
    from sslang.metrics.plots import plot_overlay

    monkeypatch.setitem(sys.modules, "sslang.mesh.render", None)  # as if render.py did not exist
    lang = load_language()
    out = plot_overlay(lang.read(SHIFTED), lang.read(GT), tmp_path / "o.png")
    assert out.read_bytes()[:4] == b"\x89PNG"


def test_confidences_give_ap_in_the_table(tmp_path):
    (tmp_path / "gt.txt").write_text(GT)
    (tmp_path / "pred.txt").write_text(GT.replace("scale_z=1.0", "scale_z=1.0  # logp=-0.2"))
    r = run("eval", str(tmp_path / "pred.txt"), str(tmp_path / "gt.txt"))
    assert r.exit_code == 0 and "AP@.25" in r.output
    data = json.loads(run("eval", str(tmp_path / "pred.txt"), str(tmp_path / "gt.txt"), "--json").stdout)
    assert data["objects"]["ap"]["map"] == [1.0, 1.0]


# -- issue 10 / 14: every class shown, empty ground truth, lenient predictions --------------------


def test_an_empty_ground_truth_folder_is_an_error(tmp_path):
    (tmp_path / "gt").mkdir()
    (tmp_path / "pred").mkdir()
    r = run("eval", str(tmp_path / "pred"), str(tmp_path / "gt"))
    assert r.exit_code == 1
    assert "no ground-truth scene files" in r.stderr
    (tmp_path / "gt" / "notes.md").write_text("not a scene")
    assert run("eval", str(tmp_path / "pred"), str(tmp_path / "gt")).exit_code == 1


def test_long_class_names_never_run_together(tmp_path):
    exts = ["prim", "curved_wall", "wall_prim", "door_state", "pillar"]
    scene = Path(__file__).resolve().parents[1] / "examples" / "extensions.ssl"
    args = [a for e in exts for a in ("--ext", e)]
    r = run("eval", *args, str(scene), str(scene))
    assert r.exit_code == 0, r.output
    header = r.stdout.splitlines()[0].split()
    for cls in ("wall", "door", "window", "curved_wall", "wall_prim", "pillar", "mean"):
        assert cls in header, header


def test_predictions_are_read_leniently_by_default_ground_truth_strictly(tmp_path):
    (tmp_path / "gt.txt").write_text(GT)
    (tmp_path / "pred.txt").write_text(GT.replace("height=2.0", "height=2.0, hieght=1") + "make_wal, id=9\n")
    r = run("eval", str(tmp_path / "pred.txt"), str(tmp_path / "gt.txt"), "--json")
    assert r.exit_code == 0, r.output
    lay = json.loads(r.stdout)["layout"]["classes"]
    assert lay["wall"]["avg_f1"] == 1.0  # the good lines count
    assert "warning" in r.stderr and "make_wal" in r.stderr
    strict = run("eval", "--strict", str(tmp_path / "pred.txt"), str(tmp_path / "gt.txt"), "--json")
    assert json.loads(strict.stdout)["layout"]["classes"]["wall"]["avg_f1"] == 0.0
    r = run("eval", str(tmp_path / "gt.txt"), str(tmp_path / "pred.txt"))
    assert r.exit_code == 1 and "make_wal" in r.stderr  # bad ground truth is an error


def test_plots_say_the_colours_they_draw_mark_missing_predictions_and_show_every_class(tmp_path, monkeypatch):
    import matplotlib.colors

    from sslang import load_language
    from sslang.mesh.render import COMPARE
    from sslang.metrics import plots

    r, g, b = matplotlib.colors.to_rgb(COMPARE[0])
    assert b > r and b > g and "ground truth (blue)" in plots.OVERLAY_TITLE  # the title names the colour drawn
    calls = []
    monkeypatch.setattr(plots, "render_plan", lambda gt, out, compare=None, title="": calls.append((compare, title)))
    gt = load_language().read(GT)
    plots.plot_overlay(None, gt, tmp_path / "o.png", title="s1")
    assert calls[0][0] is not None and len(calls[0][0]) == 0  # drawn as a comparison with nothing
    assert "no prediction" in calls[0][1]
    # Every object class is in the object figure; one scene is "1 scene".
    classes = ["chair", "table", "sofa", "bed", "lamp", "cabinet", "shelf", "mirror", "vase", "clock", "jar", "fan"]
    boxes = "\n".join(
        f"make_bbox, id={3001 + k}, class={c}, position_x={k}.0, position_y=1.0, position_z=0.5, angle_z=0.0, "
        "scale_x=0.5, scale_y=0.5, scale_z=1.0"
        for k, c in enumerate(classes)
    )
    (tmp_path / "gt.txt").write_text(GT + boxes + "\n")
    ev = evaluate_paths(tmp_path / "gt.txt", tmp_path / "gt.txt")
    figures = []
    real = plots._pyplot()

    class Keep:
        def __getattr__(self, name):
            return getattr(real, name)

        def close(self, fig):
            figures.append(fig)

    monkeypatch.setattr(plots, "_pyplot", lambda: Keep())
    plots.plot_f1_curves(ev, tmp_path / "figs")
    layout_fig, object_fig = figures
    assert layout_fig.axes[0].get_title() == "Layout F1, 1 scene"
    labels = {t.get_text() for t in object_fig.axes[0].get_legend().get_texts()}
    assert labels == set(classes)
    for fig in figures:
        real.close(fig)
