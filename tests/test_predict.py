"""``sslang predict``: inputs, bad clouds, outputs that eval and compile read, the checkpoint's language,
and the shipped model (no quality assertions: those are figures in the model card)."""

from __future__ import annotations

import gzip
import json
import re
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from sslang import load_language
from sslang.cli import main

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")

from sslang.cli.predict import coordinate_reach, default_model, find_sources, load_cloud  # noqa: E402
from sslang.decoding import Sampling  # noqa: E402
from sslang.metrics.confidence import confidences  # noqa: E402
from sslang.neural.checkpoint import read_metadata, save_checkpoint, vocabulary_tables  # noqa: E402
from sslang.neural.data import toy_room  # noqa: E402
from sslang.neural.model import build_model  # noqa: E402

POINTS_HEADER = "uid,graph_uid,px_world,py_world,pz_world,inv_dist_std,dist_std\n"


def run(*args: str):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory) -> Path:
    # An untrained tiny model, told never to stop early: its scenes have entities until the cap, so
    # that eval and compile get something to work on (the grammar keeps every one valid).
    lang = load_language()
    tok = lang.tokenizer("native")
    torch.manual_seed(0)
    model = build_model("tiny", tok)
    with torch.no_grad():
        model.decoder.head[-1].bias[tok.stop] = -1e4
    path = tmp_path_factory.mktemp("ckpt") / "tiny.safetensors"
    save_checkpoint(path, model, lang, step=1)
    return path


@pytest.fixture(scope="module")
def scenes(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("scenes")
    toy_room(root / "room_a", 4.0, 3.0, corner=(2.0, -1.0), door=True, seed=1)
    toy_room(root / "room_b", 5.0, 3.5, corner=(-3.0, 4.0), seed=2)
    return root


def _write_csv(path: Path, rows: list[str]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with gzip.open(path, "wt") as fh:
        fh.write(POINTS_HEADER + "".join(rows))
    return path


def test_folder_of_scenes_predict_eval_compile(tiny_ckpt, scenes, tmp_path):
    out = tmp_path / "preds"
    r = run("predict", scenes, "-o", out, "--model", tiny_ckpt, "--max-tokens", "60", "-q")
    assert r.exit_code == 0, r.output
    files = sorted(p.name for p in out.iterdir())
    assert files == ["room_a.txt", "room_b.txt"]
    lang = load_language()
    for f in out.iterdir():
        scene = lang.read_file(f)  # valid in the model's language
        conf = confidences(scene)
        assert len(conf) == len(scene)
        assert all(c is not None and 0 < c <= 1 for c in conf)  # probabilities from the logp comments
    assert sum(len(lang.read_file(f)) for f in out.iterdir()) > 0
    r = run("eval", out, scenes, "--json")
    assert r.exit_code == 0, r.output
    figures = json.loads(r.stdout)
    assert len(figures["per_scene"]) == 2
    r = run("compile", out / "room_a.txt", "-o", tmp_path / "a.glb")
    assert r.exit_code == 0, r.output
    assert (tmp_path / "a.glb").stat().st_size > 0


def test_world_coordinates_are_restored(tiny_ckpt, tmp_path):
    # The model decodes in the frame shifted to the cloud's minimum corner; the output must not be:
    # every coordinate is the frame's plus the origin, in the Predictor's scenes and in predict's files.
    from sslang.neural.inference import Predictor

    folder = toy_room(tmp_path / "far", 4.0, 3.0, corner=(30.0, 20.0))
    p = Predictor.from_checkpoint(tiny_ckpt)
    [pred] = p.predict([np.array([[30.0, 20.0, 0.0], [34.0, 23.0, 2.5]] * 40)], max_tokens=60)
    assert pred.origin.tolist() == [30.0, 20.0, 0.0]
    out = tmp_path / "far.txt"
    r = run("predict", folder, "-o", out, "--model", tiny_ckpt, "--max-tokens", "300", "--temperature", "1", "-q")
    assert r.exit_code == 0, r.output
    world = load_language().read_file(out)
    [source] = find_sources([folder])
    cloud, _ = load_cloud(source, coordinate_reach(p.language))
    [(_, same)] = p.predict_stream([cloud], max_tokens=300, sampling=Sampling(temperature=1.0))
    assert world == same.scene  # the file is the Predictor's scene, written and read back
    frame = p.language.tokenizer("native").detokenize(same.tokens)  # the model's own frame
    compared = 0
    for w, f in zip(world, frame, strict=True):
        for prm in w.decl.params:
            axis = getattr(prm.type, "axis", None)
            if axis:
                o = same.origin["xyz".index(axis)]
                assert w[prm.key] == pytest.approx(f[prm.key] + o, abs=1e-4), (w, prm.key)
                compared += 1
    assert compared > 10 and same.origin[0] > 29.0


def test_single_file_stdout_and_cloud_formats(tiny_ckpt, scenes, tmp_path):
    # the minimum corner at 0: world and model frames coincide, whatever a random model writes
    pts = np.random.default_rng(0).uniform([0, 0, 0], [4, 4, 2.5], size=(400, 3))
    pts[0] = 0.0
    np.savez(tmp_path / "c.npz", points=pts)
    np.savetxt(tmp_path / "d.xyz", pts)
    import trimesh

    trimesh.PointCloud(pts).export(tmp_path / "e.ply")
    for name in ("c.npz", "d.xyz", "e.ply"):
        r = run("predict", tmp_path / name, "-o", "-", "--model", tiny_ckpt, "--max-tokens", "40", "-q")
        assert r.exit_code == 0, r.output
        assert r.stdout.startswith("# predicted by sslang predict")
        load_language().read(r.stdout)
    r = run("predict", scenes, "-o", tmp_path / "x.txt", "--model", tiny_ckpt)
    assert r.exit_code == 2 and "need an output folder" in r.output


def test_refuses_to_overwrite_without_force(tiny_ckpt, scenes, tmp_path):
    out = tmp_path / "p"
    out.mkdir()
    (out / "room_a.txt").write_text("mine\n")
    r = run("predict", scenes, "-o", out, "--model", tiny_ckpt, "--max-tokens", "40", "-q")
    assert r.exit_code == 1 and "--force" in r.output
    assert (out / "room_a.txt").read_text() == "mine\n"
    assert not (out / "room_b.txt").exists()  # nothing written before the check
    r = run("predict", scenes, "-o", out, "--model", tiny_ckpt, "--max-tokens", "40", "-q", "--force")
    assert r.exit_code == 0, r.output
    assert (out / "room_a.txt").read_text().startswith("# predicted")


@pytest.mark.parametrize(
    ("rows", "message"),
    [
        ([], "empty point cloud"),
        (["1,x,nan,nan,nan,0.0001,0.001\n"] * 80, "NaN or inf"),
        ([f"{i},x,{i * 0.1},1.0,1.0,0.0001,0.001\n" for i in range(10)], "only 10 of its 10 points"),
        ([f"{i},x,{i * 0.1},1.0,1.0,0.5,0.001\n" for i in range(100)], "only 0 of its 100 points"),
        ([f"{i},x,{i * 2.0},1.0,1.0,0.0001,0.001\n" for i in range(100)], "spans 198.00 m along x"),
    ],
    ids=["empty", "all-nan", "too-few", "filtered-out", "too-large"],
)
def test_bad_clouds_are_clear_errors(tiny_ckpt, tmp_path, rows, message):
    folder = tmp_path / "bad"
    _write_csv(folder / "semidense_points.csv.gz", rows)
    r = run("predict", folder, "-o", tmp_path / "out.txt", "--model", tiny_ckpt, "-q")
    assert r.exit_code == 1
    assert message in r.output and str(folder) in r.output
    assert "Traceback" not in r.output
    assert not (tmp_path / "out.txt").exists()


def test_one_bad_scene_does_not_stop_the_others(tiny_ckpt, scenes, tmp_path):
    root = tmp_path / "mixed"
    toy_room(root / "good", 4.0, 3.0)
    _write_csv(root / "bad" / "semidense_points.csv.gz", [])
    r = run("predict", root, "-o", tmp_path / "out", "--model", tiny_ckpt, "--max-tokens", "40", "-q")
    assert r.exit_code == 1 and "1 of 2 inputs failed" in r.output
    assert (tmp_path / "out" / "good.txt").is_file() and not (tmp_path / "out" / "bad.txt").exists()


def test_inputs_that_are_not_clouds(tiny_ckpt, tmp_path):
    (tmp_path / "scene.ssl").write_text("")
    r = run("predict", tmp_path / "scene.ssl", "-o", tmp_path / "o", "--model", tiny_ckpt)
    assert r.exit_code == 1 and "not a point cloud" in r.output
    (tmp_path / "empty").mkdir()
    r = run("predict", tmp_path / "empty", "-o", tmp_path / "o", "--model", tiny_ckpt)
    assert r.exit_code == 1 and "neither a scene folder" in r.output
    r = run("predict", tmp_path / "missing", "-o", tmp_path / "o", "--model", tiny_ckpt)
    assert r.exit_code == 2 and "missing: no such file or folder" in r.output  # a usage error
    r = run("predict", tmp_path / "empty", "-o", tmp_path / "o", "--model", tmp_path / "scene.ssl")
    assert r.exit_code == 1 and "Traceback" not in r.output


def test_ext_must_match_the_checkpoint(tiny_ckpt, scenes, tmp_path):
    r = run("predict", scenes / "room_a", "-o", tmp_path / "o.txt", "--model", tiny_ckpt, "--ext", "prim")
    assert r.exit_code == 1
    assert "--ext selects [prim]" in r.output and "make_prim" in r.output
    r = run("predict", scenes / "room_a", "-o", tmp_path / "o.txt", "--model", tiny_ckpt, "--max-tokens", "40", "-q")
    assert r.exit_code == 0, r.output


def test_extension_checkpoint_writes_its_pragma(scenes, tmp_path):
    lang = load_language(["pillar"])
    path = tmp_path / "pillar.safetensors"
    save_checkpoint(path, build_model("tiny", lang.tokenizer("native")), lang)
    r = run("predict", scenes / "room_a", "-o", tmp_path / "o.txt", "--model", path, "--max-tokens", "40", "-q")
    assert r.exit_code == 0, r.output
    text = (tmp_path / "o.txt").read_text()
    assert text.startswith("# ext: pillar\n")
    r = run("check", tmp_path / "o.txt")  # the pragma selects the model's language
    assert r.exit_code == 0, r.output


def test_sampling_options(tiny_ckpt, scenes, tmp_path):
    r = run("predict", scenes / "room_a", "-o", "-", "--model", tiny_ckpt, "--samples", "3")
    assert r.exit_code == 2 and "needs sampling" in r.output
    r = run("predict", scenes / "room_a", "-o", "-", "--model", tiny_ckpt, "--top-p", "0.5", "--temperature", "1")
    assert r.exit_code == 2 and "not both" in r.output
    args = ("predict", scenes / "room_a", "-o", "-", "--model", tiny_ckpt, "--max-tokens", "80", "-q")
    a = run(*args, "--top-p", "0.9", "--samples", "2", "--seed", "3")
    b = run(*args, "--top-p", "0.9", "--samples", "2", "--seed", "3")
    assert a.exit_code == 0, a.output
    assert a.stdout == b.stdout  # seeded
    assert "best of 2 samples" in a.stdout
    # --temperature 0 is greedy: --samples with it is refused, not dropped without a word
    r = run("predict", scenes / "room_a", "-o", "-", "--model", tiny_ckpt, "--temperature", "0", "--samples", "2")
    assert r.exit_code == 2 and "--temperature 0 is greedy" in r.output
    # This model never ends a scene: the cap does, and the user is told the scene may be incomplete.
    assert "warning: cut at 80 tokens" in a.stderr
    r = run("predict", scenes / "room_a", "-o", "-", "--model", tiny_ckpt, "--device", "cuda:7", "-q")
    assert r.exit_code == 1 and "--device cuda:7: " in r.output and "Traceback" not in r.output
    r = run("predict", scenes / "room_a", "-o", "-", "--model", tiny_ckpt, "--device", "bogus", "-q")
    assert r.exit_code == 1 and "--device bogus: not a torch device" in r.output


def test_find_sources_names_collisions(tmp_path):
    for d in ("x/s", "y/s"):
        _write_csv(tmp_path / d / "semidense_points.csv.gz", [])
    with pytest.raises(Exception, match=r"both write s\.txt"):
        find_sources([tmp_path / "x" / "s", tmp_path / "y" / "s"])


def test_coordinate_reach_follows_the_declarations():
    reach = coordinate_reach(load_language())
    assert set(reach) == {"x", "y", "z"} and all(v[0] > 0 for v in reach.values())


# -- the shipped model ------------------------------------------------------------------------


def _shipped() -> Path:
    try:
        return default_model()
    except Exception as e:
        pytest.skip(f"no shipped model: {e}")


def test_shipped_model_matches_its_declared_language():
    path = _shipped()
    assert path.stat().st_size <= 25 * 2**20
    meta = read_metadata(path)
    lang = load_language(meta["language"]["extensions"])
    # trained on the language this install declares: the same declarations, every token and slot
    # meaning the same (the hash itself may come from another sslang version)
    assert sorted((f.name, f.text) for f in lang.fragments) == sorted(
        (f["name"], f["text"]) for f in meta["language"]["fragments"]
    )
    assert vocabulary_tables(lang.tokenizer(meta["profile"])) == meta["vocabulary"]
    assert meta["config"]["d_model"] > 0 and meta["step"] > 0


def test_shipped_recipe_files_are_valid_recipes_of_the_shipped_model():
    # The model card's rerun: each stage's config file loads, and the last stage (small.toml) trains
    # the architecture and the target order of the shipped weights.
    import importlib.resources

    from sslang.neural.model import PRESETS, config_from_dict
    from sslang.neural.train import recipe_from

    path = _shipped()
    shipped = importlib.resources.files("sslang.neural") / "shipped"
    stages = {
        name: recipe_from(str(shipped / f"{name}.toml"))
        for name in (
            "rooms",
            "ase",
            "ase2",
            "ase3",
            "ase4",
            "ase5",
            "ase6",
            "ase7",
            "ase8",
            "ase9",
            "ase10",
            "ase11",
            "ase12",
            "ase13",
            "small",
        )
    }
    meta = read_metadata(path)
    last = stages["small"]
    assert config_from_dict({**PRESETS[last.model].as_dict(), **last.model_overrides}) == config_from_dict(
        meta["config"]
    )
    assert last.order == meta["train_args"]["order"] and last.distance_loss == meta["train_args"]["distance_loss"]
    assert last.steps == meta["step"] == meta["train_args"]["steps"]
    assert last.min_seen == meta["train_args"]["min_seen"]


def test_model_info_prints_the_shipped_figures_rounded():
    res = run("model", "info", _shipped())
    assert res.exit_code == 0, res.output
    line = next(x for x in res.output.splitlines() if x.startswith("validation"))
    assert re.fullmatch(r"validation   step \d+: loss \d\.\d{4}, average F1 \d\.\d{3}", line), line


def test_shipped_model_predicts_a_valid_scene_fast(tmp_path):
    _shipped()
    folder = toy_room(tmp_path / "room", 4.0, 3.0, door=True, points_per_m2=400)
    t0 = time.perf_counter()
    r = run("predict", folder, "-o", tmp_path / "p.txt", "--max-tokens", "400", "-q")
    seconds = time.perf_counter() - t0
    assert r.exit_code == 0, r.output
    scene = load_language().read_file(tmp_path / "p.txt")
    assert len(confidences(scene)) == len(scene)
    assert seconds < 60


def test_drafting_writes_the_same_scenes_and_defaults_to_the_models_draft(tmp_path):
    from sslang.cli.predict import predict_command
    from sslang.neural.model import DRAFT

    default = next(p for p in predict_command.params if p.name == "draft").default
    assert default == DRAFT
    _shipped()
    folder = toy_room(tmp_path / "room", 5.0, 4.0, door=True, points_per_m2=400)
    texts = []
    for draft in ("0", "3", str(DRAFT)):
        out = tmp_path / f"p{draft}.txt"
        r = run("predict", folder, "-o", out, "--draft", draft, "-q")
        assert r.exit_code == 0, r.output
        texts.append(out.read_text(encoding="utf-8"))
    # The same tokens; the log-probabilities of a drafted call (several positions at once) may
    # differ from one position at a time in the last float bits, so they are compared as numbers.
    logp = re.compile(r"logp=(-?[0-9.e+-]+)")
    assert len({logp.sub("logp=", t) for t in texts}) == 1 and "make_wall" in texts[0]
    values = [np.array([float(v) for v in logp.findall(t)]) for t in texts]
    assert len(values[0]) > 0 and all(np.allclose(v, values[0], rtol=1e-4, atol=1e-5) for v in values)


def test_prefix_completes_the_known_walls(tiny_ckpt, scenes, tmp_path):
    lang = load_language()
    gt = lang.read_file(scenes / "room_a" / "ase_scene_language.txt")
    walls = tmp_path / "walls.ssl"
    walls.write_text("".join(line for line in gt.write().splitlines(keepends=True) if line.startswith("make_wall")))
    out = tmp_path / "full.txt"
    args = ("predict", scenes / "room_a", "-o", out, "--model", tiny_ckpt, "--max-tokens", "200", "-q")
    r = run(*args, "--prefix", walls)
    assert r.exit_code == 0, r.output
    pred = lang.read_file(out)
    known = lang.read_file(walls)  # a checkpoint without train_args keeps the file's order
    assert len(pred) > len(known)
    for a, b in zip(pred.of("make_wall")[: len(known)], known, strict=True):
        assert all(abs(a[k] - b[k]) <= 0.05 for k in ("a_x", "a_y", "b_x", "b_y"))  # within a resolution step
    # The known entities come back as written, ids and values (not the tokens' 5 cm grid); what is
    # decoded after them names them by those ids, and takes ids of its own.
    odd = tmp_path / "odd.ssl"
    odd.write_text(known.replace([w.replace(id=w.id + 10, a_x=w["a_x"] + 0.0123) for w in known.entities]).write())
    r = run(*args, "--force", "--prefix", odd)
    assert r.exit_code == 0, r.output
    pred, mine = lang.read_file(out), lang.read_file(odd)
    assert [(e.command, e.values) for e in pred.entities[: len(mine)]] == [(e.command, e.values) for e in mine]
    walls_out = [e.id for e in pred.of("make_wall")]
    assert len(set(walls_out)) == len(walls_out)
    for e in pred:
        if e.command in ("make_door", "make_window"):
            assert e["wall0_id"] in walls_out
    # The --prefix file is never written over, even with --force; nor a scene folder's ground truth.
    r = run(
        "predict",
        scenes / "room_a",
        "-o",
        odd,
        "--model",
        tiny_ckpt,
        "--max-tokens",
        "60",
        "-q",
        "--force",
        "--prefix",
        odd,
    )
    assert r.exit_code == 1 and "refusing to overwrite the input" in r.output
    assert lang.read_file(odd).write() == mine.write()
    truth = scenes / "room_a" / "ase_scene_language.txt"
    r = run("predict", scenes / "room_a", "-o", truth, "--model", tiny_ckpt, "--max-tokens", "60", "-q", "--force")
    assert r.exit_code == 1 and "refusing to overwrite the input" in r.output
    # a folder of <scene>.txt prefixes; a scene without one is an error naming it
    folder = tmp_path / "known"
    folder.mkdir()
    (folder / "room_a.txt").write_text(walls.read_text())
    r = run(
        "predict", scenes, "-o", tmp_path / "o", "--model", tiny_ckpt, "--max-tokens", "200", "-q", "--prefix", folder
    )
    assert r.exit_code == 1 and "no room_b.txt" in r.output
    assert (tmp_path / "o" / "room_a.txt").is_file()


def test_a_prefix_takes_the_order_the_model_was_trained_on(tiny_ckpt, scenes, tmp_path):
    from sslang.neural.checkpoint import load_checkpoint

    lang = load_language()
    ck = load_checkpoint(tiny_ckpt)
    canonical = tmp_path / "canonical.safetensors"
    save_checkpoint(canonical, ck.model, lang, step=1, train_args={"order": "canonical"})
    gt = lang.read_file(scenes / "room_a" / "ase_scene_language.txt")
    walls = tmp_path / "walls.ssl"
    walls.write_text("".join(line for line in gt.write().splitlines(keepends=True) if line.startswith("make_wall")))
    known = lang.read_file(walls)
    assert [e.id for e in known.canonical()] != [e.id for e in known]  # the toy room lists walls off order
    out = tmp_path / "full.txt"
    args = ("predict", scenes / "room_a", "-o", out, "--model", canonical, "--max-tokens", "200", "-q")
    r = run(*args, "--prefix", walls)
    assert r.exit_code == 0, r.output
    pred = lang.read_file(out).of("make_wall")[: len(known)]
    for a, b in zip(pred, known.canonical(), strict=True):
        assert all(abs(a[k] - b[k]) <= 0.05 for k in ("a_x", "a_y", "b_x", "b_y"))


def test_beam_search_writes_valid_scenes(tiny_ckpt, scenes, tmp_path):
    out = tmp_path / "beam"
    r = run("predict", scenes, "-o", out, "--model", tiny_ckpt, "--max-tokens", "60", "--beam", "3", "-q")
    assert r.exit_code == 0, r.output
    for f in out.iterdir():
        assert "beam search, 3 beams" in f.read_text()
        load_language().read_file(f)
    r = run("predict", scenes, "-o", out, "--model", tiny_ckpt, "--beam", "3", "--top-p", "0.5", "--force")
    assert r.exit_code == 2 and "--beam" in r.output
