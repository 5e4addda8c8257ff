"""Language core: read + validate throughput against a plain split reader, tokenizer speed, Language build time.

Two baselines: a plain reader that only splits each line on ", " and "=" and calls
float() / int(), building a dict per entity (no validation, no positions), and
Meta's released reader restated (the same, plus its class lookup, key filtering,
parameter reordering and parent-wall scan). sslang's reader builds typed entities, checks every value against its
declared range, resolves every reference and keeps source positions. Both read
the same in-memory corpus (real ASE files when ../shared is present, else the
golden files) in the same process; the figure is the ratio of their throughputs.
"""

from __future__ import annotations

import gc
import statistics
import time
from pathlib import Path

from sslang import load_language
from sslang.catalog import base_fragments, extension_fragment
from sslang.language import build_language

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "fixtures"
ALL = ("prim", "curved_wall", "wall_prim", "door_state", "pillar")


def corpus(target_bytes: int) -> tuple[list[str], str]:
    files = sorted(SHARED.glob("ase/*/ase_scene_language.txt")) + sorted(SHARED.glob("released_model_outputs/*.txt"))
    source = "real ASE files"
    if not files:
        files = [p for p in sorted((ROOT / "tests" / "golden").glob("*.ssl")) if "ext:" not in p.read_text()]
        source = "golden files"
    texts = [p.read_text(encoding="utf-8") for p in files]
    out: list[str] = []
    while sum(map(len, out)) < target_bytes:
        out.extend(texts)
    return out, source


def plain_reader(text: str) -> list:
    out = []
    for line in text.splitlines():
        if not line:
            continue
        parts = line.split(", ")
        params = {}
        for part in parts[1:]:
            key, value = part.split("=")
            if key == "class":
                params[key] = value
            elif key == "id" or "_id" in key:
                params[key] = int(value)
            else:
                params[key] = float(value)
        out.append((parts[0], params))
    return out


# Meta's released reader, restated: per line rstrip and split, find the entity class by a loop
# over the four classes, keep known keys with their dtype, reorder the parameters into the
# class's definition order, and give each door or window its parent wall by a scan.
_DEFS = {
    "make_wall": ["id", "a_x", "a_y", "a_z", "b_x", "b_y", "b_z", "height", "thickness"],
    "make_door": ["id", "wall0_id", "wall1_id", "position_x", "position_y", "position_z", "width", "height"],
    "make_window": ["id", "wall0_id", "wall1_id", "position_x", "position_y", "position_z", "width", "height"],
    "make_bbox": ["id", "class", "position_x", "position_y", "position_z", "angle_z", "scale_x", "scale_y", "scale_z"],
}
_DTYPES = {
    c: {k: (str if k == "class" else int if k == "id" or "_id" in k else float) for k in keys}
    for c, keys in _DEFS.items()
}


def release_reader(text: str) -> list:
    entities = []
    for line in text.splitlines(keepends=True):
        line = line.rstrip()
        entries = line.split(", ")
        command = entries[0]
        for cls in _DEFS:
            if cls == command:
                break
        dtypes = _DTYPES[cls]
        params = {}
        for entry in entries[1:]:
            key, value = entry.split("=")
            if key in dtypes:
                params[key] = dtypes[key](value)
        params = {k: params[k] for k in _DEFS[cls] if k in params}
        parent = None
        if cls in ("make_door", "make_window"):
            for e in entities:
                if e[1]["id"] == params["wall0_id"]:
                    parent = e
        entities.append((cls, params, parent))
    return entities


def _best(fn, repeat: int) -> float:
    """Fastest of ``repeat`` calls, timed as ``timeit`` does: the cyclic garbage collector is
    paused while the clock runs and the result is freed after it stops, for every reader
    alike, so a collection triggered by an earlier run is not charged to the next one."""
    times = []
    for _ in range(repeat):
        gc.collect()
        gc.disable()
        try:
            t = time.perf_counter()
            result = fn()
            times.append(time.perf_counter() - t)
        finally:
            gc.enable()
        del result
    return min(times)


def run(quick: bool = False) -> list[dict]:
    rows: list[dict] = []
    lang = load_language()
    texts, source = corpus(1_000_000 if quick else 8_000_000)
    size = sum(len(t.encode("utf-8")) for t in texts)
    repeat = 2 if quick else 5
    # Interleave the two readers so machine noise hits both alike.
    plain_t, release_t, ours_t = [], [], []
    for _ in range(repeat):
        plain_t.append(_best(lambda: [plain_reader(t) for t in texts], 1))
        release_t.append(_best(lambda: [release_reader(t) for t in texts], 1))
        ours_t.append(_best(lambda: [lang.read(t) for t in texts], 1))
    plain_s, release_s, ours_s = min(plain_t), min(release_t), min(ours_t)
    mb = size / 1e6
    for name, secs in (("plain split reader", plain_s), ("the release's reader", release_s)):
        rows.append(
            {
                "benchmark": f"read+validate ({source}, {mb:.1f} MB)",
                "metric": "throughput",
                "value": mb / ours_s,
                "unit": "MB/s",
                "baseline": f"{name} {mb / secs:.1f} MB/s",
                "ratio": secs / ours_s,
            }
        )
    scenes = [lang.read(t) for t in texts[: max(1, len(texts) // (8 if quick else 2))]]
    for profile in ("native", "ase"):
        tok = lang.tokenizer(profile)
        n_tokens = sum(len(tok.tokenize(s)) for s in scenes)
        secs = _best(lambda tok=tok: [tok.tokenize(s) for s in scenes], repeat)
        rows.append(
            {"benchmark": f"tokenize ({profile})", "metric": "throughput", "value": n_tokens / secs, "unit": "tokens/s"}
        )
        seqs = [tok.tokenize(s).tokens for s in scenes]
        secs = _best(lambda tok=tok, seqs=seqs: [tok.detokenize(t) for t in seqs], repeat)
        rows.append(
            {
                "benchmark": f"detokenize ({profile})",
                "metric": "throughput",
                "value": n_tokens / secs,
                "unit": "tokens/s",
            }
        )
    for name, exts in (("base", ()), ("base + 5 extensions", ALL)):
        frags = base_fragments() + [extension_fragment(e) for e in exts]
        times = []
        for _ in range(3 if quick else 10):
            t = time.perf_counter()
            build_language(frags)
            times.append(time.perf_counter() - t)
        rows.append(
            {
                "benchmark": f"Language build ({name})",
                "metric": "median time",
                "value": statistics.median(times) * 1e3,
                "unit": "ms",
            }
        )
    return rows


if __name__ == "__main__":
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from run import main

    raise SystemExit(main(["language", *sys.argv[1:]]))
