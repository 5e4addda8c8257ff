"""``sslang predict`` end to end, with the shipped model (or ``$SSLANG_BENCH_MODEL``).

Rows (see benchmarks/run.py):
- per ASE-size scene, end to end (read the points, filter, voxelize, encode, decode, write the
  text), batch 1, greedy: sslang's loop (KV cache, forced tokens skip the model, 6 tokens drafted
  ahead of each call, as ``sslang predict`` does) against the release's loop on the same weights
  (batch 1, no cache, the whole prefix re-run every step, the model called for every token). Both
  run under the same mask and give the same tokens (checked);
- the decode alone, both ways, and the time common to both (read, voxelize, encode), which bounds
  the end-to-end ratio;
- drafting: the decode with drafts against the same loop without (``--draft 0``), alternating
  which runs first, with the model calls of each;
- throughput at batch 8 (scenes/s, 24 scenes: voxelize, encode, decode, find, refine) with
  continuous batching (a finished scene's row takes the next scene), against the same scenes one
  at a time, and against fixed batches of 8 (each decoding until its longest scene ends, as
  ``sslang predict`` did before, ``Predictor.predict(continuous=False)``);
- the mask's share of a decode step, measured directly: the steps of the decoded scenes replayed,
  once through the model alone (cached steps) and once through the automaton alone (apply + advance).

The scenes are ``sslang synth --style ase`` scenes (ASE-size: several rooms, ~100k points), made
in a temporary folder unless ``$SSLANG_BENCH_SCENES`` names a folder of scene folders.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np


def _scenes(n: int) -> list[Path]:
    root = os.environ.get("SSLANG_BENCH_SCENES")
    if root:
        folders = sorted(p.parent for p in Path(root).glob("*/semidense_points.csv.gz"))
        if len(folders) >= n:
            return folders[:n]
    from sslang.synth.dataset import synthesize

    out = Path(tempfile.mkdtemp(prefix="bench_predict_")) / "data"
    synthesize(out, n, 4242, (), progress=False)
    return sorted(p.parent for p in out.glob("*/semidense_points.csv.gz"))


def _model_path() -> Path:
    from sslang.cli.predict import default_model

    env = os.environ.get("SSLANG_BENCH_MODEL")
    return Path(env) if env else default_model()


def run(quick: bool = False) -> list[dict[str, Any]]:
    import torch

    from sslang.cli.predict import Source, coordinate_reach, load_cloud, scene_text
    from sslang.decoding import GREEDY, decode
    from sslang.neural.inference import Predictor, voxel_batch
    from sslang.neural.model import DRAFT, voxel_positions

    # one thread unless OMP_NUM_THREADS says otherwise: on a shared 2-core machine two threads spin
    threads = int(os.environ.get("OMP_NUM_THREADS", "1"))
    torch.set_num_threads(threads)
    n = 2 if quick else 4
    many = _scenes(4 if quick else 24)  # batch 8 on 24 scenes: rows are refilled twice
    folders = many[:n]
    path = _model_path()
    pred = Predictor.from_checkpoint(path)
    lang, model, auto = pred.language, pred.model, pred.automaton
    reach = coordinate_reach(lang, pred.profile)
    cap = 400 if quick else None
    out_dir = Path(tempfile.mkdtemp(prefix="bench_predict_out_"))
    rows: list[dict[str, Any]] = []
    name = f"{path.name}, {len(folders)} ASE-style scenes, {threads} thread(s)"

    def ours(folder: Path) -> tuple[float, np.ndarray]:
        t0 = time.perf_counter()
        pts, _ = load_cloud(Source(folder.name, folder, "folder"), reach)
        [p] = pred.predict([pts], sampling=GREEDY, max_tokens=cap, batch_size=1)
        (out_dir / f"{folder.name}.txt").write_text(scene_text(p.scene, p.entity_logprobs))
        return time.perf_counter() - t0, p.tokens

    drafted: list[tuple[float, float, int, int, bool]] = []  # (drafted s, plain s, calls each, same)

    @torch.no_grad()
    def release(folder: Path) -> tuple[float, np.ndarray, float, float, float]:
        t0 = time.perf_counter()
        pts, _ = load_cloud(Source(folder.name, folder, "folder"), reach)
        v = pred.voxelize(pts)
        memory, mask = model.encode(voxel_batch([v]))
        common = time.perf_counter() - t0
        step = model.step_function(memory, mask, use_cache=False)
        length = min(cap or model.config.max_length, model.config.max_length, auto.max_length)
        t1 = time.perf_counter()
        dec = decode(step, auto, 1, max_length=length, sampling=GREEDY, skip_forced=False, origin=[tuple(v.origin)])
        release_decode = time.perf_counter() - t1
        scene = auto.tokenizer.detokenize(dec.tokens[0], tuple(v.origin))
        (out_dir / f"{folder.name}.release.txt").write_text(scene_text(scene, dec.entity_logprobs[0]))
        total = time.perf_counter() - t0
        # sslang's decode alone, on the same encoding, off the release's clock: with drafts and
        # without, alternating which runs first (this machine drifts within seconds).
        timed = {}
        for draft in (DRAFT, 0) if len(drafted) % 2 == 0 else (0, DRAFT):
            t1 = time.perf_counter()
            step = model.step_function(memory, mask, use_cache=True)
            d = decode(step, auto, 1, max_length=length, origin=[tuple(v.origin)], draft=draft)
            timed[draft] = (time.perf_counter() - t1, d)
        (td, dd), (tp, dp) = timed[DRAFT], timed[0]
        drafted.append((td, tp, dd.model_calls, dp.model_calls, np.array_equal(dd.tokens[0], dp.tokens[0])))
        return total, dec.tokens[0], common, release_decode, td

    ours(folders[0])  # warm-up (tables, allocator)
    t_ours, t_rel, same, lengths = [], [], 0, []
    common, dec_rel, dec_ours = [], [], []
    for f in folders:
        a, ta = ours(f)
        b, tb, c, dr, do = release(f)
        t_ours.append(a)
        t_rel.append(b)
        common.append(c)
        dec_rel.append(dr)
        dec_ours.append(do)
        lengths.append(len(ta))
        same += int(np.array_equal(ta, tb))
    mo, mr = float(np.mean(t_ours)), float(np.mean(t_rel))
    rows.append(
        {
            "benchmark": "predict end to end, batch 1",
            "metric": f"s a scene ({name}, {np.mean(lengths):.0f} tokens on average, {same}/{len(folders)} identical)",
            "value": mo,
            "unit": "s",
            "baseline": f"release loop (no cache, prefix re-run): {mr:.3g} s",
            "ratio": mr / mo,
        }
    )

    if pred.refine:  # the refiner's share of ours: it reads the encoding again for every opening
        from sslang.neural.refine import refine_scenes

        pts, _ = load_cloud(Source(folders[0].name, folders[0], "folder"), reach)
        [p] = pred.predict([pts], sampling=GREEDY, max_tokens=cap, batch_size=1)
        v = pred.voxelize(pts)
        one = voxel_batch([v])
        encoded = model.encode(one, centres=True)
        t0 = time.perf_counter()
        reps = 20
        for _ in range(reps):
            refine_scenes(model.refiner, [p.scene], lang, *encoded, [v.origin], voxels=voxel_positions(one))
        tr = (time.perf_counter() - t0) / reps
        viewed = ", with its view" if model.refiner.viewing else ""
        rows.append(
            {
                "benchmark": "refiner, batch 1",
                "metric": f"s a scene (its openings and objects read again{viewed}; "
                f"{tr / mo:.1%} of predict end to end)",
                "value": tr,
                "unit": "s",
                "baseline": f"predict end to end: {mo:.3g} s",
                "ratio": mo / tr,
            }
        )
        if pred.find:  # and the finder's: it reads the encoding at every 10 cm of every wall
            from sslang.neural.find import find_scenes

            t0 = time.perf_counter()
            for _ in range(reps):
                find_scenes(model.refiner, [p.scene], [p.entity_logprobs], lang, *encoded, [v.origin])
            tf = (time.perf_counter() - t0) / reps
            rows.append(
                {
                    "benchmark": "finder, batch 1",
                    "metric": f"s a scene (anchors along its walls read; {tf / mo:.1%} of predict end to end)",
                    "value": tf,
                    "unit": "s",
                    "baseline": f"predict end to end: {mo:.3g} s",
                    "ratio": mo / tf,
                }
            )

    # Where the time goes: reading, voxelizing and encoding are the same in both loops, so the end-to-end
    # ratio can never exceed (common + release decode) / common, however fast the decode is.
    mc, mdo, mdr = (float(np.mean(x)) for x in (common, dec_ours, dec_rel))
    rows.append(
        {
            "benchmark": "decode alone, batch 1",
            "metric": f"s a scene (read + voxelize + encode, common to both loops: {mc:.3g} s; "
            f"end-to-end ratio at most {(mc + mdr) / mc:.3g}x)",
            "value": mdo,
            "unit": "s",
            "baseline": f"release loop: {mdr:.3g} s",
            "ratio": mdr / mdo,
        }
    )

    td, tp, cd, cp = (float(np.sum([x[i] for x in drafted])) for i in range(4))
    rows.append(
        {
            "benchmark": f"decode alone, batch 1, {DRAFT} tokens drafted a call",
            "metric": f"s a scene ({cp / cd:.2f}x fewer model calls: {cd / len(drafted):.0f} against "
            f"{cp / len(drafted):.0f}; same tokens {sum(x[4] for x in drafted)}/{len(drafted)})",
            "value": td / len(drafted),
            "unit": "s",
            "baseline": f"no drafts (--draft 0): {tp / len(drafted):.3g} s",
            "ratio": tp / td,
        }
    )

    clouds = [load_cloud(Source(f.name, f, "folder"), reach)[0] for f in many]
    t0 = time.perf_counter()
    singles = pred.predict(clouds, sampling=GREEDY, max_tokens=cap, batch_size=1)
    one = len(clouds) / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    stream = pred.predict(clouds, sampling=GREEDY, max_tokens=cap, batch_size=8)  # continuous batching
    eight = len(clouds) / (time.perf_counter() - t0)
    # Fixed batches of 8, as predict did before continuous batching: each batch decodes until its
    # longest scene ends (finished scenes leave the model's batch, but nothing takes their rows);
    # the finder and the refiner then read the whole batch at once.
    t0 = time.perf_counter()
    fixed = [p.tokens for p in pred.predict(clouds, sampling=GREEDY, max_tokens=cap, batch_size=8, continuous=False)]
    chunked = len(clouds) / (time.perf_counter() - t0)
    same = sum(np.array_equal(a.tokens, b.tokens) for a, b in zip(singles, stream, strict=True))
    same_fixed = sum(np.array_equal(a.tokens, b) for a, b in zip(singles, fixed, strict=True))
    lengths = [len(p.tokens) for p in singles]
    rows.append(
        {
            "benchmark": "predict throughput, batch 8 (continuous)",
            "metric": f"scenes/s (encode, decode, find, refine; {len(clouds)} scenes of "
            f"{min(lengths)}-{max(lengths)} tokens)",
            "value": eight,
            "unit": "scenes/s",
            "baseline": f"batch 1: {one:.3g} scenes/s; same tokens {same}/{len(clouds)}",
            "ratio": eight / one,
        }
    )
    rows.append(
        {
            "benchmark": "continuous batching, batch 8",
            "metric": f"scenes/s (encode, decode, find, refine; {len(clouds)} scenes)",
            "value": eight,
            "unit": "scenes/s",
            "baseline": f"fixed batches of 8: {chunked:.3g} scenes/s; same tokens {same_fixed}/{len(clouds)}",
            "ratio": eight / chunked,
        }
    )

    # The mask's share: replay each decoded scene's steps through the model alone and the mask alone.
    model_s = mask_s = 0.0
    steps = 0
    tok = auto.tokenizer
    with torch.no_grad():
        for cloud in clouds[:2]:
            [p] = pred.predict([cloud], sampling=GREEDY, max_tokens=cap, batch_size=1)
            v = pred.voxelize(cloud)
            memory, mask = model.encode(voxel_batch([v]))
            seq = torch.as_tensor(p.tokens, dtype=torch.long)[None]
            batch = auto.start(1, len(p.tokens), backend="torch", origin=[tuple(v.origin)])
            slots = torch.full_like(seq, tok.pad_slot)
            slots[0, 0] = tok.start_slot
            logits_rows = []
            t0 = time.perf_counter()
            for t in range(1, seq.shape[1]):
                logits = torch.zeros(1, model.vocab_size)
                logits_rows.append(logits)
                batch.apply(logits)
                batch.advance(seq[:, t])
                slots[0, t] = batch.slots[0]
            mask_s += time.perf_counter() - t0
            step = model.step_function(memory, mask, use_cache=True)
            cache = None
            t0 = time.perf_counter()
            for t in range(1, seq.shape[1]):
                _, cache = step(seq[:, :t], slots[:, :t], cache)
            model_s += time.perf_counter() - t0
            steps += seq.shape[1] - 1
    rows.append(
        {
            "benchmark": "mask share of a decode step, batch 1",
            "metric": f"mask (apply + advance) / (mask + cached model step), {steps} steps",
            "value": mask_s / (mask_s + model_s),
            "unit": "fraction",
            "baseline": f"mask {1e6 * mask_s / steps:.0f} us, model {1e3 * model_s / steps:.2f} ms a step",
            "ratio": None,
        }
    )
    return rows
