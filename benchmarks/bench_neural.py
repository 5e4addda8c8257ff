"""The SceneScript network on the CPU: encoder, decoder training, generation with the KV cache, DDP.

Rows (see benchmarks/run.py):
- encoder forward+backward at ``paper`` size on a real-size scene (about 70k voxels, simulated by
  ``sslang synth``), against spconv's CPU build on the same weights (outputs checked equal). spconv
  is benchmark-only, installed by hand without its dependencies (they would pull a CUDA torch):
  ``pip install --no-deps spconv cumm pccm ccimport pybind11 fire portalocker ninja``. Its CPU
  backward is patched here with ``spconv.pytorch.ops.get_current_stream = lambda: 0``; without it
  the row says so. spconv 2.3.8's CPU build is not deterministic with 2 threads at this size (two
  runs of one SubMConv3d on the same 70k voxels differ by up to 3.4 on a few rows; ours is
  bit-stable and matches a brute-force sum there), so the "max |difference|" row can be far from 0:
  compare with OMP_NUM_THREADS=1 (0.0 at 22k);
- the same with ``train --precision bf16``'s autocast (bfloat16 products) against float32;
- decoder training tokens/s (teacher forcing, forward+backward) for ``small`` and ``paper``, in
  float32 and with bfloat16 products;
- greedy generation tokens/s with the KV cache against recomputing the prefix, batch 1 and 16, for
  ``small`` and ``paper``, and the time a ``paper`` decoder takes to write a 500-token scene
  (goal ≤ 2 s; cache ≥ 5× faster than recomputing at 500 tokens), and with int8 weights in its
  linear layers (``predict --int8``) against float32;
- the int8 ``paper`` decoder in the real decode loop (``sslang.decoding.decode``: the mask, KV
  cache) writing a given 500-token program (a synthetic apartment's, walls to boxes; its token at
  each position gets +1000 on the untrained model's logits, as a model that writes it would),
  with 6 tokens drafted a call (``predict --draft``) against none, alternating, best of two each;
- training throughput (scenes/s) of ``small``: one process against 2-process DDP (gloo, torchrun).

Torch uses its default thread count (2 here); ``torch.compile`` is not used (slower on this CPU).
"""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sslang import load_language
from sslang.decoding import decode
from sslang.neural.model import DRAFT, PRESETS, build_model
from sslang.neural.quantize import quantize_int8
from sslang.neural.sparse import SparseTensor
from sslang.voxels import voxelize


def _time(f, repeat: int) -> float:
    f()  # warm-up
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        f()
        best = min(best, time.perf_counter() - t)
    return best


def _scene_voxels(target: int, quick: bool) -> np.ndarray:
    """Voxel coordinates + features of simulated scenes placed side by side, up to ``target`` voxels."""
    from sslang.ase import load_scene_folder
    from sslang.synth.dataset import generate_scene

    root = Path(tempfile.mkdtemp()) / "data"
    clouds = []
    total, k, shift = 0, 0, 0.0
    while total < target and k < 12:
        generate_scene(root, k, seed=11)
        xyz = load_scene_folder(root / f"scene_{k:06d}").points.xyz.copy()
        xyz[:, 0] += shift - xyz[:, 0].min()
        shift = xyz[:, 0].max() + 1.0
        clouds.append(xyz)
        total = len(voxelize(np.concatenate(clouds)))
        k += 1
    return np.concatenate(clouds)


def _spconv_trunk(enc, spconv):
    """spconv modules with the encoder's weights (spconv's layout is ours: out, kx, ky, kz, in)."""
    import spconv.pytorch as sp

    def subm(conv, key):
        m = sp.SubMConv3d(
            conv.weight.shape[-1], conv.weight.shape[0], conv.kernel_size, bias=False, indice_key=key, algo=None
        )
        m.weight.data.copy_(conv.weight.data)
        return m

    def down(conv):
        m = sp.SparseConv3d(conv.weight.shape[-1], conv.weight.shape[0], 2, stride=2, bias=False)
        m.weight.data.copy_(conv.weight.data)
        return m

    levels = [(subm(enc.stem, "stem"), [(subm(b.conv1, "l0"), subm(b.conv2, "l0")) for b in enc.stem_blocks])]
    for i, (d, stage) in enumerate(zip(enc.downs, enc.stages, strict=True)):
        levels.append((down(d), [(subm(b.conv1, f"l{i + 1}"), subm(b.conv2, f"l{i + 1}")) for b in stage]))
    return levels


def _spconv_forward(enc, levels, coords, feats, batch_size, spconv):
    import spconv.pytorch as sp

    def norm(module, x):  # the same per-scene GroupNorm, on spconv's voxel order
        return x.replace_feature(module.normalize(x.features, x.indices[:, 0].long(), batch_size))

    # spconv drops a last odd row in each strided conv: a spatial shape of whole coarsest cells keeps them
    cell = 2 ** len(enc.downs)
    spatial = (((coords[:, 1:].max(0).values // cell) + 1) * cell).tolist()
    x = sp.SparseConvTensor(feats, coords.int(), spatial, batch_size)
    x = levels[0][0](x)
    x = x.replace_feature(torch.relu(norm(enc.stem_norm, x).features))
    blocks = [enc.stem_blocks, *enc.stages]
    norms = [None, *enc.down_norms]
    for li, (first, convs) in enumerate(levels):
        if li > 0:
            x = first(x)
            x = x.replace_feature(torch.relu(norm(norms[li], x).features))
        for (c1, c2), block in zip(convs, blocks[li], strict=True):
            y = c1(x)
            y = y.replace_feature(torch.relu(norm(block.norm1, y).features))
            y = c2(y)
            y = norm(block.norm2, y)
            x = y.replace_feature(torch.relu(y.features + x.features))
    return x


def _encoder_rows(quick: bool) -> list[dict[str, Any]]:
    torch.manual_seed(0)
    lang = load_language()
    cfg = PRESETS["small" if quick else "paper"]
    model = build_model(cfg, lang.tokenizer("native"))
    enc = model.encoder
    pts = _scene_voxels(8_000 if quick else 70_000, quick)
    v = voxelize(pts)
    coords = torch.cat([torch.zeros(len(v), 1, dtype=torch.int64), torch.from_numpy(v.coords.astype(np.int64))], 1)
    feats = torch.from_numpy(v.features)
    params = sum(p.numel() for p in enc.parameters())

    def ours(bf16: bool = False):
        enc.zero_grad()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):  # as train --precision bf16
            out = enc.sparse_forward(SparseTensor.from_coords(coords, feats, 1))
        out.features.square().mean().backward()
        return out

    t_ours = _time(ours, 1 if quick else 2)
    t_bf16 = _time(lambda: ours(True), 1 if quick else 2)
    size = f"{'small' if quick else 'paper'} ({params / 1e6:.1f}M), {len(v)} voxels"
    rows = [
        dict(benchmark=f"encoder fwd+bwd, {size}", metric="best", value=t_ours, unit="s", baseline=None),
        dict(
            benchmark=f"encoder fwd+bwd, bf16 products (train --precision bf16), {size}",
            metric="best",
            value=t_bf16,
            unit="s",
            baseline=f"float32 ({t_ours:.2f} s)",
            ratio=t_ours / t_bf16,
        ),
    ]
    try:
        import spconv.pytorch as sp
        import spconv.pytorch.ops as ops
    except ImportError:
        rows[0]["baseline"] = "spconv unavailable: install by hand (see the module docstring)"
        return rows
    ops.get_current_stream = lambda: 0  # its CPU backward asks for a CUDA stream otherwise
    levels = _spconv_trunk(enc, sp)

    def theirs():
        for lv in levels:
            for m in [lv[0], *[c for pair in lv[1] for c in pair]]:
                m.zero_grad()
        out = _spconv_forward(enc, levels, coords, feats, 1, sp)
        out.features.square().mean().backward()
        return out

    a, b = ours(), theirs()
    ka = a.coords.coords.numpy()
    kb = b.indices.long().numpy()
    oa = np.lexsort(ka.T[::-1])
    ob = np.lexsort(kb.T[::-1])
    same = np.array_equal(ka[oa], kb[ob])
    err = float((a.features.detach()[oa] - b.features.detach()[ob]).abs().max()) if same else float("nan")
    t_sp = _time(theirs, 1 if quick else 2)
    spconv = f"spconv {_spconv_version()} CPU"
    rows[0].update(baseline=spconv, ratio=t_sp / t_ours)
    rows[1].update(baseline=f"{spconv} ({t_sp:.2f} s); float32 ours {t_ours:.2f} s", ratio=t_sp / t_bf16)
    rows.append(
        dict(
            benchmark="encoder output vs spconv (same weights)",
            metric="max |difference|",
            value=err,
            unit="",
            baseline="same voxels" if same else "DIFFERENT voxels",
        )
    )
    return rows


def _spconv_version() -> str:
    try:
        from importlib.metadata import version

        return version("spconv")
    except Exception:
        return "?"


def _decoder_training_rows(quick: bool) -> list[dict[str, Any]]:
    rows = []
    lang = load_language()
    tok = lang.tokenizer("native")
    for name in ("small",) if quick else ("small", "paper"):
        torch.manual_seed(0)
        dec = build_model(PRESETS[name], tok).decoder
        b, t, m = (4, 128, 64) if quick else (8, 512, 256)
        d = PRESETS[name].d_model
        tokens = torch.randint(0, tok.vocab_size, (b, t))
        slots = torch.randint(0, tok.n_slots, (b, t))
        memory = torch.randn(b, m, d)
        mask = torch.ones(b, m, dtype=torch.bool)
        opt = torch.optim.AdamW(dec.parameters(), lr=1e-4)

        def step(dec=dec, tokens=tokens, slots=slots, memory=memory, mask=mask, opt=opt, bf16=False):
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                logits = dec(tokens, slots, memory, mask)
            loss = torch.nn.functional.cross_entropy(logits.flatten(0, 1).float(), tokens.flatten())
            loss.backward()
            opt.step()
            opt.zero_grad()

        s = _time(step, 1 if quick else 2)
        s16 = _time(lambda step=step: step(bf16=True), 1 if quick else 2)
        shape = f"B={b} T={t}, {m} memory tokens"
        rows.append(
            dict(
                benchmark=f"decoder training step, {name}, {shape}", metric="tokens/s", value=b * t / s, unit="tokens/s"
            )
        )
        rows[-1]["step_s"] = s
        rows.append(
            dict(
                benchmark=f"decoder training step, {name}, bf16 products, {shape}",
                metric="tokens/s",
                value=b * t / s16,
                unit="tokens/s",
                baseline=f"float32 ({b * t / s:.0f} tokens/s)",
                ratio=s / s16,
            )
        )
    return rows


def _generate(dec, memory, mask, n: int, cache: bool) -> float:
    b = memory.shape[0]
    tokens = torch.ones(b, 1, dtype=torch.long)
    slots = torch.ones(b, 1, dtype=torch.long)
    t0 = time.perf_counter()
    with torch.no_grad():
        if cache:
            kv = dec.new_cache(memory, mask)
            logits = dec.step(tokens, slots, kv)[:, -1]
            for _ in range(n - 1):
                nxt = logits.argmax(-1, keepdim=True)
                logits = dec.step(nxt, slots[:, :1], kv)[:, -1]
        else:
            seq, sl = tokens, slots
            for _ in range(n):
                logits = dec(seq, sl, memory, mask)[:, -1]
                seq = torch.cat([seq, logits.argmax(-1, keepdim=True)], 1)
                sl = torch.cat([sl, slots[:, :1]], 1)
    return time.perf_counter() - t0


class _Replay:
    """A step function that writes ``program``: the model runs as usual (same cost), and the
    program's token at each position gets +1000 on its logits."""

    def __init__(self, inner: Any, program: np.ndarray):
        self.inner, self.program = inner, torch.as_tensor(program, dtype=torch.long)

    def verify(self, tokens: torch.Tensor, slots: torch.Tensor, cache: Any, n: int):
        z, cache = self.inner.verify(tokens, slots, cache, n)
        t = tokens.shape[1]
        for j, p in enumerate(range(t - n + 1, t + 1)):  # the logits at j are of position p's token
            if p < len(self.program):
                z[:, j, self.program[p]] += 1000.0
        return z, cache

    def __call__(self, tokens: torch.Tensor, slots: torch.Tensor, cache: Any):
        z, cache = self.verify(tokens, slots, cache, 1)
        return z[:, 0], cache

    def rewind(self, cache: Any, length: int) -> Any:
        return self.inner.rewind(cache, length)


def _apartment_program(tok: Any) -> np.ndarray:
    """The native tokens of a synthetic apartment (``sslang synth --style apartment``: 1404 tokens)."""
    from sslang.synth.styles import get_style, make_scene

    made = make_scene(get_style("apartment"), tok.language, 0, 0, points=False)
    return tok.tokenize(made.target.canonical()).tokens


def _drafted_rows(model: Any, memory: torch.Tensor, mask: torch.Tensor, n: int) -> list[dict[str, Any]]:
    """The int8 paper decoder writing the first ``n`` tokens of a program, with drafts and without."""
    from sslang.automaton import build_automaton

    lang = load_language()
    auto, tok = build_automaton(lang, "native"), lang.tokenizer("native")
    program = _apartment_program(tok)
    int8 = copy.deepcopy(model)
    quantize_int8(int8.decoder)
    seconds: dict[int, float] = {0: float("inf"), DRAFT: float("inf")}
    calls, same = {}, []
    with torch.no_grad():
        for draft in (0, DRAFT, 0, DRAFT):
            step = _Replay(int8.step_function(memory, mask), program)
            t0 = time.perf_counter()
            out = decode(step, auto, 1, max_length=n, draft=draft)
            seconds[draft] = min(seconds[draft], time.perf_counter() - t0)
            calls[draft] = out.model_calls
            same.append(out.tokens[0])
    written = len(same[0])
    kept = sum(int(np.array_equal(a, same[0])) for a in same)
    return [
        dict(
            benchmark=f"paper decoder, int8, {DRAFT} tokens drafted a call, writes a {written}-token program",
            metric=f"time ({calls[0] / calls[DRAFT]:.2f}x fewer model calls: {calls[DRAFT]} against {calls[0]}; "
            f"same tokens {kept}/{len(same)})",
            value=seconds[DRAFT],
            unit="s",
            baseline=f"no drafts: {seconds[0]:.2f} s; goal 2 s",
            ratio=seconds[0] / seconds[DRAFT],
        )
    ]


def _generation_rows(quick: bool) -> list[dict[str, Any]]:
    rows = []
    tok = load_language().tokenizer("native")
    n = 100 if quick else 500
    for name in ("small",) if quick else ("small", "paper"):
        torch.manual_seed(0)
        model = build_model(PRESETS[name], tok).eval()
        dec = model.decoder
        d = PRESETS[name].d_model
        for b in (1, 16):
            memory, mask = torch.randn(b, 256, d), torch.ones(b, 256, dtype=torch.bool)
            t_cache = _generate(dec, memory, mask, n, True)
            t_full = _generate(dec, memory, mask, n, False) if (b == 1 or name == "small" or quick) else None
            if name == "paper" and b == 1:
                # int8 weights against float32, alternating, best of two each: this machine's speed
                # drifts by tens of percent within minutes, and the ratio should not measure that.
                int8 = copy.deepcopy(dec)
                quantize_int8(int8)
                t_int8 = _generate(int8, memory, mask, n, True)
                t_cache = min(t_cache, _generate(dec, memory, mask, n, True))
                t_int8 = min(t_int8, _generate(int8, memory, mask, n, True))
            row = dict(
                benchmark=f"greedy generation, {name}, batch {b}, {n} tokens, 256 memory tokens",
                metric="tokens/s with KV cache",
                value=b * n / t_cache,
                unit="tokens/s",
                seconds=t_cache,
            )
            if t_full is not None:
                row.update(baseline=f"recompute the prefix ({b * n / t_full:.0f} tokens/s)", ratio=t_full / t_cache)
            if name == "paper" and b == 1:
                row["baseline"] = (row.get("baseline") or "") + f"; goal: {n} tokens in <= 2 s, cache >= 5x"
                rows.append(
                    dict(
                        benchmark=f"paper decoder writes a {n}-token scene",
                        metric="time",
                        value=t_cache,
                        unit="s",
                        baseline="goal 2 s",
                    )
                )
                rows.append(
                    dict(
                        benchmark=f"paper decoder, int8 weights (predict --int8), writes a {n}-token scene",
                        metric="time",
                        value=t_int8,
                        unit="s",
                        baseline=f"float32 weights ({t_cache:.2f} s); goal 2 s",
                        ratio=t_cache / t_int8,
                    )
                )
                rows.extend(_drafted_rows(model, memory, mask, n))
            rows.append(row)
    return rows


def _ddp_rows(quick: bool) -> list[dict[str, Any]]:
    from sslang.neural.data import toy_room

    root = Path(tempfile.mkdtemp())
    rng = np.random.default_rng(0)
    for i in range(16):
        w, d = rng.uniform(3, 8, size=2)
        toy_room(root / "data" / f"room{i:02d}", float(w), float(d), door=bool(i % 2), seed=i, points_per_m2=400)
    steps = 4 if quick else 10
    args = ["--config", "small", "--data", str(root / "data"), "--steps", str(steps), "--batch-size", "8"]
    args += ["--val-fraction", "0", "--ckpt-every", "1000", "--log-every", str(steps), "--warmup", "2", "-q"]
    args += ["--cache-dir", str(root / "cache")]
    out = []
    for label, cmd, env in (
        ("1 process", [sys.executable, "-m", "sslang.neural.train"], {}),
        (
            "2-process DDP (gloo)",
            [
                sys.executable,
                "-m",
                "torch.distributed.run",
                "--standalone",
                "--nproc_per_node=2",
                "-m",
                "sslang.neural.train",
            ],
            {"OMP_NUM_THREADS": "1"},
        ),
    ):
        run = root / label.split()[0]
        r = subprocess.run([*cmd, *args, "--out", str(run)], capture_output=True, text=True, env={**os.environ, **env})
        if r.returncode != 0:
            out.append(
                dict(
                    benchmark=f"training small, {label}", metric="failed", value=None, unit="", baseline=r.stderr[-300:]
                )
            )
            continue
        rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
        out.append(
            dict(
                benchmark=f"training small, {label}, batch 8 toy rooms",
                metric="scenes/s",
                value=rows[-1]["scenes_per_s"],
                unit="scenes/s",
            )
        )
    if len(out) == 2 and out[0]["value"] and out[1]["value"]:
        out[1]["baseline"] = "1 process"
        out[1]["ratio"] = out[1]["value"] / out[0]["value"]
    return out


def run(quick: bool = False) -> list[dict[str, Any]]:
    rows = []
    rows += _encoder_rows(quick)
    rows += _decoder_training_rows(quick)
    rows += _generation_rows(quick)
    rows += _ddp_rows(quick)
    return rows


if __name__ == "__main__":  # one section at a time, printed as it finishes
    quick = "--quick" in sys.argv
    for section in (_encoder_rows, _decoder_training_rows, _generation_rows, _ddp_rows):
        for r in section(quick):
            print(r, flush=True)
