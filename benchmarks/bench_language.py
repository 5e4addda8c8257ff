"""Language core: read + validate throughput against a plain split reader, tokenizer speed, Language build time.

The baseline reader is what Meta's released reader does: split each line on ", "
and "=", and call float() / int(), building a dict per entity; no validation, no
positions. sslang's reader builds typed entities, checks every value against its
declared range, resolves every reference and keeps source positions. Both read
the same in-memory corpus (real ASE files when ../shared is present, else the
golden files) in the same process; the figure is the ratio of their throughputs.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

from sslang import load_language
from sslang.language import _base_fragments, _extension_fragment, build_language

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


def _best(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def run(quick: bool = False) -> list[dict]:
    rows: list[dict] = []
    lang = load_language()
    texts, source = corpus(1_000_000 if quick else 8_000_000)
    size = sum(len(t.encode("utf-8")) for t in texts)
    repeat = 2 if quick else 5
    # Interleave the two readers so machine noise hits both alike.
    plain_t, ours_t = [], []
    for _ in range(repeat):
        plain_t.append(_best(lambda: [plain_reader(t) for t in texts], 1))
        ours_t.append(_best(lambda: [lang.read(t) for t in texts], 1))
    plain_s, ours_s = min(plain_t), min(ours_t)
    mb = size / 1e6
    rows.append(
        {
            "benchmark": f"read+validate ({source}, {mb:.1f} MB)",
            "metric": "throughput",
            "value": mb / ours_s,
            "unit": "MB/s",
            "baseline": f"plain split reader {mb / plain_s:.1f} MB/s",
            "ratio": plain_s / ours_s,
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
        frags = _base_fragments() + [_extension_fragment(e) for e in exts]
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
