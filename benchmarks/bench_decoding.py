"""Constrained decoding: table build, mask + advance per token, sampling overhead, grammar engines.

Rows (see benchmarks/run.py):
- build: the automaton of the base language with every extension, both profiles (goal 10 ms);
- mask + advance per sequence per token on the CPU, batch 1 and 64, numpy and torch (median, p99.9
  and max over the steps; the step includes adding the mask to a [B, V] logits array), and the
  one-sequence Cursor at batch 1;
- constrained vs unconstrained sampling of the same logits, as a share of one decode step of a
  ~35M-parameter torch TransformerDecoder (one new token against one memory token: the cost of
  the weights alone, a lower bound of any real step, so the share is an upper bound);
- xgrammar and llguidance on the same language (their grammar dialects, one distinct two-letter
  string per token id), masks checked equal to ours on random walks, per-token time ratio.
"""

from __future__ import annotations

import gc
import os
import time
from contextlib import contextmanager
from typing import Any

import numpy as np

from sslang import available_extensions, load_language
from sslang.automaton import Automaton, build_automaton
from sslang.tokenizer import Tokenizer

FULL = tuple(available_extensions())


@contextmanager
def _quiet():
    """The garbage collector off while timing (applied to every side alike): its pauses are not ours."""
    was = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def _stats(ns: np.ndarray) -> tuple[float, float, float]:
    return float(np.median(ns)), float(np.percentile(ns, 99.9)), float(ns.max())


def _walks(auto: Automaton, batch: int, length: int, seed: int, stop_weight: float = 0.05) -> np.ndarray:
    """Valid token sequences (budget and references respected), long: STOP is rarely chosen early
    (``stop_weight`` 0: only when the budget leaves nothing else)."""
    rng = np.random.default_rng(seed)
    b = auto.start(batch, length, backend="numpy")
    out = np.full((batch, length), auto.tokenizer.pad, dtype=np.int64)
    out[:, 0] = auto.tokenizer.start
    for t in range(1, length):
        m = b.mask()
        score = rng.random(m.shape)
        score[:, auto.tokenizer.stop] *= stop_weight  # STOP when it is the only choice, rarely otherwise
        out[:, t] = x = np.where(m, score, -1.0).argmax(axis=1)
        b.advance(x)
    return out


# -- build ----------------------------------------------------------------------


def bench_build(quick: bool) -> list[dict]:
    lang = load_language(FULL)
    rows = []
    for profile in ("native", "ase"):
        tok = lang.tokenizer(profile)
        times = []
        for _ in range(5 if quick else 40):
            t0 = time.perf_counter()
            a = Automaton(tok)
            times.append(time.perf_counter() - t0)
        ms = float(np.median(times)) * 1e3
        rows.append(
            dict(
                benchmark=f"build {profile} (base + {len(FULL)} extensions)",
                metric="median",
                value=ms,
                unit="ms",
                baseline="goal 10 ms",
                ratio=10.0 / ms,
                states=a.n_states,
                mask_rows=len(a.rows),
            )
        )
    return rows


# -- mask + advance ---------------------------------------------------------------


def _time_batch(auto: Automaton, walks: np.ndarray, backend: str, steps: int, origin: list | None = None) -> np.ndarray:
    """Per-sequence ns of apply + advance; with ``origin`` (one per row) the batch has its own mask rows."""
    b_size, length = walks.shape
    if backend == "torch":
        import torch

        seqs: Any = torch.from_numpy(walks)
        logits: Any = torch.randn(b_size, auto.vocab_size)
        out: Any = torch.empty_like(logits)
    else:
        seqs = walks
        logits = np.random.default_rng(0).normal(size=(b_size, auto.vocab_size)).astype(np.float32)
        out = np.empty_like(logits)
    cols = [seqs[:, t].contiguous() if backend == "torch" else np.ascontiguousarray(seqs[:, t]) for t in range(length)]
    times = np.empty(steps, dtype=np.int64)
    clock = time.perf_counter_ns
    done = 0
    while done < steps:
        batch = auto.start(b_size, length, backend=backend, origin=origin)
        for t in range(1, length):
            if done == steps:
                break
            t0 = clock()
            batch.apply(logits, out=out)
            batch.advance(cols[t])
            times[done] = clock() - t0
            done += 1
    return times / b_size


def _time_cursor(auto: Automaton, walks: np.ndarray, steps: int, copy: bool = False) -> np.ndarray:
    """Cursor steps: the mask (the bitmask bytes of ``cur.mask_row``, a row of a constant table, or
    with ``copy`` that row copied into a bitmask buffer as the engines fill one) and advance."""
    bits = [r.tobytes() for r in _packed_rows(auto)]
    buf = np.empty(len(bits[0]), dtype=np.uint8)
    times = np.empty(steps, dtype=np.int64)
    clock = time.perf_counter_ns
    done = 0
    seqs = walks.tolist()
    while done < steps:
        for seq in seqs:
            cur = auto.cursor(len(seq))
            for t in seq[1:]:
                if done == steps:
                    break
                t0 = clock()
                if copy:
                    buf[:] = memoryview(bits[cur.mask_row])
                else:
                    bits[cur.mask_row]
                cur.advance(t)
                times[done] = clock() - t0
                done += 1
            if done == steps:
                break
    return times


def _block_cursor(auto: Automaton, seqs: list[list[int]]) -> float:
    """Mean ns per token of whole walks timed at once (no clock call per step)."""
    bits = [r.tobytes() for r in _packed_rows(auto)]
    clock = time.perf_counter_ns
    total = n = 0
    for seq in seqs:
        cur = auto.cursor(len(seq))
        t0 = clock()
        for t in seq[1:]:
            bits[cur.mask_row]
            cur.advance(t)
        total += clock() - t0
        n += len(seq) - 1
    return total / n


def _time_batch_bits(auto: Automaton, walks: np.ndarray, steps: int) -> np.ndarray:
    """numpy batch: the bitmask rows of every sequence ([B, V/32] int32) and advance: the engines' work."""
    packed = _packed_rows(auto)
    b_size, length = walks.shape
    cols = [np.ascontiguousarray(walks[:, t]) for t in range(length)]
    times = np.empty(steps, dtype=np.int64)
    clock = time.perf_counter_ns
    done = 0
    while done < steps:
        batch = auto.start(b_size, length, backend="numpy")
        for t in range(1, length):
            if done == steps:
                break
            t0 = clock()
            packed.take(batch.row(), 0)
            batch.advance(cols[t])
            times[done] = clock() - t0
            done += 1
    return times / b_size


def _packed_rows(auto: Automaton) -> np.ndarray:
    """The runtime mask rows as int32 bitmasks (xgrammar / llguidance layout)."""
    bits = np.packbits(auto.rows, axis=1, bitorder="little")
    pad = (-bits.shape[1]) % 4
    return np.ascontiguousarray(np.pad(bits, ((0, 0), (0, pad)))).view(np.int32)


def bench_steps(quick: bool) -> list[dict]:
    auto = build_automaton(load_language(FULL), "native")
    walks = _walks(auto, 64, auto.max_length, seed=1)
    rows = []
    n1 = 20_000 if quick else 1_000_000
    configs = [
        ("cursor", 1, n1),
        ("numpy", 1, n1 // (4 if quick else 1)),
        ("torch", 1, n1 // (4 if quick else 1)),
        ("numpy", 64, (2_000 if quick else 62_500)),
        ("torch", 64, (2_000 if quick else 62_500)),
        # Every row with its own origin: the same step, over the batch's own copy of the mask rows.
        ("numpy", -64, (2_000 if quick else 62_500)),
        ("torch", -64, (2_000 if quick else 62_500)),
    ]
    try:
        import torch  # noqa: F401
    except ImportError:
        configs = [c for c in configs if c[0] != "torch"]
    plain: dict[str, float] = {}
    for backend, b, steps in configs:
        origins = None
        if b < 0:  # per-row origins (a voxel shift or point-cloud corner per scene)
            b = -b
            origins = [(0.05 * (i % 7), -0.1 * (i % 5), 0.02 * i) for i in range(b)]
        with _quiet():
            # Warm-up (tables built, caches and allocator settled), then the timed run.
            if backend == "cursor":
                _time_cursor(auto, walks, 2000)
                ns = _time_cursor(auto, walks, steps)
            else:
                _time_batch(auto, walks[:b], backend, 200, origins)
                ns = _time_batch(auto, walks[:b], backend, steps, origins)
        med, p999, mx = _stats(ns)
        name = f"mask + advance, {backend}, batch {b}" + (", an origin per row" if origins else "")
        if b == 64 and origins is None:
            plain[backend] = med
        seq_steps = steps * b
        for metric, value in (("median", med), ("p99.9", p999), ("max", mx)):
            baseline, ratio = ("goal 1000 ns at batch 64", 1000.0 / value) if b == 64 else (None, None)
            if origins is not None and metric == "median" and backend in plain:
                baseline, ratio = f"{backend}, batch 64, no origin (this run)", plain[backend] / value
            rows.append(
                dict(
                    benchmark=name,
                    metric=metric,
                    value=value,
                    unit="ns / sequence / token",
                    baseline=baseline,
                    ratio=ratio,
                    steps=steps,
                    sequence_tokens=seq_steps,
                )
            )
    return rows


# -- sampling overhead vs a decoder step ---------------------------------------------


def _decoder(vocab: int) -> tuple[Any, int]:
    import torch
    from torch import nn

    class Decoder(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            d = 512
            self.embed = nn.Embedding(vocab, d)
            self.slots = nn.Embedding(128, d)
            layer = nn.TransformerDecoderLayer(d, 8, 2048, dropout=0.0, batch_first=True)
            self.layers = nn.TransformerDecoder(layer, 8)
            self.head = nn.Linear(d, vocab)

        def forward(self, tokens: torch.Tensor, slots: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
            x = self.embed(tokens) + self.slots(slots)
            return self.head(self.layers(x, memory)[:, -1])

    model = Decoder().eval()
    return model, sum(p.numel() for p in model.parameters())


def bench_overhead(quick: bool) -> list[dict]:
    try:
        import torch
    except ImportError:
        return []
    from sslang.decoding import Sampling, choose

    auto = build_automaton(load_language(FULL), "native")
    model, params = _decoder(auto.vocab_size)
    sampling = Sampling(temperature=1.0, top_p=0.9)
    rows = []
    for b in (1, 32):
        memory = torch.randn(b, 1, 512)
        tokens = torch.ones(b, 1, dtype=torch.long)
        with torch.no_grad():
            for _ in range(3):
                model(tokens, tokens, memory)
            t_model = []
            for _ in range(5 if quick else 30):
                t0 = time.perf_counter_ns()
                model(tokens, tokens, memory)
                t_model.append(time.perf_counter_ns() - t0)
        step_ns = float(np.median(t_model))
        logits = torch.randn(b, auto.vocab_size) * 3
        gen = torch.Generator().manual_seed(0)
        n = 300 if quick else 3000
        free, bound = np.empty(n), np.empty(n)
        batch = auto.start(b, backend="torch")
        buf = torch.empty_like(logits)
        for i in range(n):
            u = torch.rand(b, generator=gen)
            t0 = time.perf_counter_ns()
            choose(logits, sampling, u)
            t1 = time.perf_counter_ns()
            x = choose(batch.apply(logits, out=buf), sampling, u)
            batch.advance(x)
            t2 = time.perf_counter_ns()
            free[i], bound[i] = t1 - t0, t2 - t1
            if i % 64 == 63 and bool(batch.finished.all()):
                batch = auto.start(b, backend="torch")
        extra = float(np.median(bound) - np.median(free))
        rows += [
            dict(
                benchmark=f"decoder step ({params / 1e6:.1f}M params), batch {b}",
                metric="median",
                value=step_ns / 1e3,
                unit="µs",
            ),
            dict(
                benchmark=f"sampling top-p 0.9, batch {b}",
                metric="unconstrained median",
                value=float(np.median(free)) / 1e3,
                unit="µs",
            ),
            dict(
                benchmark=f"sampling top-p 0.9, batch {b}",
                metric="constrained median (mask + advance)",
                value=float(np.median(bound)) / 1e3,
                unit="µs",
            ),
            dict(
                benchmark=f"constraint overhead, batch {b}",
                metric="share of a decode step",
                value=100 * extra / step_ns,
                unit="%",
                baseline="goal 1 %",
                ratio=1.0 / (100 * extra / step_ns) if extra > 0 else None,
            ),
            dict(
                benchmark=f"constrained throughput, batch {b}",
                metric="vs unconstrained",
                value=100 * (step_ns + float(np.median(free))) / (step_ns + float(np.median(bound))),
                unit="%",
                baseline="goal 99 %",
            ),
        ]
    return rows


# -- xgrammar and llguidance ----------------------------------------------------------

_LETTERS = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz"


def _token_string(i: int) -> str:
    """Token i as two ASCII letters: distinct, fixed width (never a prefix of another), one byte each
    (with multi-byte one-character tokens llguidance also met forced bytes no token spells: see
    :func:`to_lark`)."""
    return _LETTERS[i // len(_LETTERS)] + _LETTERS[i % len(_LETTERS)]


def _span(lo: int, hi: int) -> list[tuple[str, str]]:
    """Tokens [lo, hi) as (first letter, the second letters) groups."""
    n = len(_LETTERS)
    out = []
    for row in range(lo // n, (hi - 1) // n + 1):
        a, b = max(lo, row * n), min(hi, (row + 1) * n)
        out.append((_LETTERS[row], "".join(_LETTERS[j % n] for j in range(a, b))))
    return out


def grammar_rules(auto: Automaton) -> dict[str, list[list[str]]]:
    """The grammar-only language (order, required references; no budget, no ordinal windows) as rules.

    Each rule is a list of alternatives, each a list of items: a rule name, or ("chars", lo, hi).
    Written from the tokenizer structure: ``chain_i_f`` = the entities of commands i.. given flags f.
    """
    tok: Tokenizer = auto.tokenizer
    cmds = tok.commands
    bits = auto._flag_bit
    rules: dict[str, list[list[Any]]] = {}
    for c in cmds:
        items: list[Any] = [
            ("chars", tok.part, tok.part + 1),
            ("chars", tok.command_token[c], tok.command_token[c] + 1),
        ]
        for f, (lo, hi) in zip(tok.fields[c], auto.spans[c], strict=True):
            items.append(("chars", lo, hi) if f.none_token is None else ("or", (lo, hi), f.none_token))
        rules[f"e_{c}"] = [items]
    n = len(cmds)
    for i in range(n, -1, -1):
        for fl in range(1 << len(bits)):
            name = f"chain_{i}_{fl}"
            if i == n:
                rules[name] = [[]]
                continue
            c = cmds[i]
            have = {x for x, b in bits.items() if fl & b}
            rest = [f"chain_{i + 1}_{fl}"]
            rules[name] = [[f"e_{c}", f"chain_{i}_{fl | bits.get(c, 0)}"], rest] if auto.required[c] <= have else [rest]
    rules["start"] = [["chain_0_0"]]
    return rules


def _groups(x: Any) -> list[tuple[str, str]]:
    return _span(x[1], x[2]) if x[0] == "chars" else _span(*x[1]) + _span(x[2], x[2] + 1)


def to_ebnf(rules: dict) -> str:
    """xgrammar's EBNF."""

    def item(x: Any) -> str:
        if isinstance(x, str):
            return x
        return "(" + " | ".join(f'"{a}" [{b}]' for a, b in _groups(x)) + ")"

    lines = [f"root ::= {rules['start'][0][0]}"]
    for name, alts in rules.items():
        if name != "start":
            lines.append(f"{name} ::= " + " | ".join(" ".join(item(x) for x in a) or '""' for a in alts))
    return "\n".join(lines)


def to_lark(rules: dict) -> str:
    """llguidance's Lark dialect.

    ``no_forcing``: by default llguidance turns bytes the grammar forces (every command token starts
    with "A") into tokens by re-tokenizing the text so far plus those bytes with the vocabulary's
    tokenizer. Our vocabulary is a fixed-width code with no one-byte tokens, so "ACA" (PART plus
    the forced "A") has no tokenization and the matcher ran one byte out of step with the tokens
    (after PART it allowed "FA".."Fz" instead of "AF"): the masks differed on every step after a
    forced byte. Without forcing, the grammar alone decides, as for ours (atomic tokens).
    """

    def item(x: Any) -> str:
        if isinstance(x, str):
            return x
        return "/" + "|".join(f"{a}[{b}]" for a, b in _groups(x)) + "/"

    return '%llguidance {"no_forcing": true}\n' + "\n".join(
        f"{name}: " + " | ".join(" ".join(item(x) for x in a) for a in alts) for name, alts in rules.items()
    )


#: Engines the run may leave out, named explicitly: SSLANG_BENCH_SKIP=xgrammar,llguidance
SKIP_ENV = "SSLANG_BENCH_SKIP"


def _missing(engine: str, error: Exception, notes: list[dict]) -> None:
    """An engine that cannot run fails the benchmark run, unless it is skipped by name: a row that
    silently disappears reads as a comparison that was made."""
    skip = {x.strip() for x in os.environ.get(SKIP_ENV, "").split(",") if x.strip()}
    if engine in skip:
        notes.append(dict(benchmark=engine, metric=f"skipped ({SKIP_ENV})", value=None, unit=str(error)[:80]))
        return
    raise RuntimeError(
        f"{engine} is not usable ({type(error).__name__}: {error}); install it (README, Benchmarks) "
        f"or skip it explicitly with {SKIP_ENV}={engine}"
    ) from error


def bench_engines(quick: bool) -> list[dict]:
    """Per-token time of xgrammar and llguidance against ours on the same walks, in one run.

    Every engine step is "fill the next-token bitmask, accept the token". Masks are compared with
    ours on every step of every walk (outside the timed region). Ratios use the mean per token of
    whole walks timed at once (no clock call per step, on every side); medians and tails come from
    per-step timings. Batch 64: xgrammar's BatchGrammarMatcher (its threads) against our numpy batch.
    """
    auto = build_automaton(load_language(FULL), "native")
    tok = auto.tokenizer
    v = auto.vocab_size
    vocab = [_token_string(i) for i in range(v)]
    rules = grammar_rules(auto)
    walks = _walks(auto, 64, 300 if quick else tok.max_length, seed=2)
    seqs = [w[: int(np.flatnonzero(w == tok.stop)[0]) + 1].tolist() for w in walks]
    timed = seqs[:8] if quick else seqs
    engines: dict[str, Any] = {}
    notes: list[dict] = []
    try:
        import xgrammar as xgr

        t0 = time.perf_counter()
        compiled = xgr.GrammarCompiler(
            xgr.TokenizerInfo(vocab, xgr.VocabType.RAW, stop_token_ids=[tok.stop])
        ).compile_grammar(to_ebnf(rules))
        compile_s = time.perf_counter() - t0
        bitmask = xgr.allocate_token_bitmask(1, v)

        def xgr_run(seq: list[int], check: bool) -> tuple[list[int], int, int]:
            m = xgr.GrammarMatcher(compiled)
            before = auto.trace(seq)[:-1] if check else None
            times, bad, clock = [], 0, time.perf_counter_ns
            t_all = clock()
            for k, t in enumerate(seq[1:]):
                t0 = clock()
                m.fill_next_token_bitmask(bitmask)
                if t != tok.stop:
                    m.accept_token(t)
                times.append(clock() - t0)
                if before is not None:
                    bad += _differs(bitmask.numpy()[0], auto, int(before[k]))
            return times, bad, clock() - t_all

        def xgr_block(seq: list[int]) -> int:
            m = xgr.GrammarMatcher(compiled)
            fill, accept, stop = m.fill_next_token_bitmask, m.accept_token, tok.stop
            t0 = time.perf_counter_ns()
            for t in seq[1:]:
                fill(bitmask)
                if t != stop:
                    accept(t)
            return time.perf_counter_ns() - t0

        engines["xgrammar"] = (xgr_run, xgr_block, compile_s)
    except Exception as e:
        xgr = None
        _missing("xgrammar", e, notes)
    try:
        import llguidance
        import llguidance.numpy as lgnp

        class Vocab:
            eos_token_id, bos_token_id = tok.stop, None
            special_token_ids: tuple[int, ...] = ()
            tokens = tuple(c.encode() for c in vocab)

            def __call__(self, s: str | bytes) -> list[int]:
                s = s.decode() if isinstance(s, bytes) else s
                n = len(_LETTERS)
                return [_LETTERS.index(s[i]) * n + _LETTERS.index(s[i + 1]) for i in range(0, len(s) - 1, 2)]

        t0 = time.perf_counter()
        lltok = llguidance.LLTokenizer(llguidance.TokenizerWrapper(Vocab()), slices=[])
        grammar = llguidance.LLMatcher.grammar_from_lark(to_lark(rules))
        llguidance.LLMatcher(lltok, grammar)
        compile_s = time.perf_counter() - t0
        lbits = lgnp.allocate_token_bitmask(1, v)

        def llg_run(seq: list[int], check: bool) -> tuple[list[int], int, int]:
            m = llguidance.LLMatcher(lltok, grammar)
            before = auto.trace(seq)[:-1] if check else None
            times, bad, clock = [], 0, time.perf_counter_ns
            t_all = clock()
            for k, t in enumerate(seq[1:]):
                t0 = clock()
                lgnp.fill_next_token_bitmask(m, lbits)
                m.consume_token(t)
                times.append(clock() - t0)
                if before is not None:
                    bad += _differs(lbits[0], auto, int(before[k]))
            if m.is_error():
                bad += 1
            return times, bad, clock() - t_all

        def llg_block(seq: list[int]) -> int:
            m = llguidance.LLMatcher(lltok, grammar)
            fill, consume = lgnp.fill_next_token_bitmask, m.consume_token
            t0 = time.perf_counter_ns()
            for t in seq[1:]:
                fill(m, lbits)
                consume(t)
            return time.perf_counter_ns() - t0

        engines["llguidance"] = (llg_run, llg_block, compile_s)
    except Exception as e:
        _missing("llguidance", e, notes)

    n_tokens = sum(len(q) - 1 for q in timed)
    rows: list[dict] = []
    with _quiet():
        _block_cursor(auto, timed[:2])  # warm-up
        ours = _time_cursor(auto, walks[: len(timed)], n_tokens)
        # Alternating rounds (ours, then each engine, over all timed walks), so load from other
        # processes hits every side alike; each side's best round counts.
        block = {"sslang": float("inf"), **{name: float("inf") for name in engines}}
        for _ in range(3 if quick else 5):
            block["sslang"] = min(block["sslang"], _block_cursor(auto, timed))
            for name, (_, run_block, _) in engines.items():
                block[name] = min(block[name], sum(run_block(q) for q in timed) / n_tokens)
        # Batch 64 on walks that run to the cap, over the steps before any STOP (the engines take no PAD).
        long = _walks(auto, 64, 300 if quick else tok.max_length, seed=3, stop_weight=0.0)
        common = min(int(np.flatnonzero(w == tok.stop)[0]) for w in long) - 1
        _time_batch_bits(auto, long[:, : common + 1], 100)  # warm-up
        ours64 = _time_batch_bits(auto, long[:, : common + 1], common)
        xgr64 = _xgr_batch(xgr, compiled, long, common) if xgr is not None else None
    med = float(np.median(ours))
    rows += [
        dict(benchmark="sslang Cursor on the engines' walks", metric="median (per step)", value=med, unit="ns / token"),
        dict(benchmark="sslang Cursor on the engines' walks", metric="p99.9", value=_stats(ours)[1], unit="ns / token"),
        dict(
            benchmark="sslang Cursor on the engines' walks",
            metric="mean (whole walks)",
            value=block["sslang"],
            unit="ns / token",
            steps=n_tokens,
        ),
    ]
    for name, (run_engine, _, compile_s) in engines.items():
        all_times, bad = [], 0
        with _quiet():
            for q in seqs:  # masks checked on every walk; per-step times on the timed walks
                times, b, _ = run_engine(q, True)
                if q in timed:
                    all_times += times
                bad += b
        e_med, e_p999, e_max = _stats(np.array(all_times, dtype=np.float64))
        rows += [
            dict(benchmark=f"{name} mask + advance", metric="median (per step)", value=e_med, unit="ns / token"),
            dict(benchmark=f"{name} mask + advance", metric="p99.9", value=e_p999, unit="ns / token"),
            dict(benchmark=f"{name} mask + advance", metric="max", value=e_max, unit="ns / token"),
            dict(
                benchmark=f"{name} mask + advance",
                metric="mean (whole walks)",
                value=block[name],
                unit="ns / token",
                baseline="sslang Cursor, batch 1",
                ratio=block[name] / block["sslang"],
                steps=n_tokens,
            ),
            dict(benchmark=f"{name} grammar compile", metric="once", value=compile_s * 1e3, unit="ms"),
            dict(
                benchmark=f"{name} masks equal to sslang's grammar masks",
                metric="differing steps",
                value=bad,
                unit=f"of {sum(len(q) - 1 for q in seqs)} steps",
            ),
        ]
    if ours64 is not None:
        o64 = float(np.median(ours64))
        rows.append(
            dict(
                benchmark="sslang numpy batch 64 (bitmask rows + advance)",
                metric="median",
                value=o64,
                unit="ns / sequence / token",
                p999=_stats(ours64)[1],
            )
        )
        fastest = min((block[n], n) for n in engines) if engines else None
        if fastest is not None:
            rows.append(
                dict(
                    benchmark=f"{fastest[1]} (batch 1) vs sslang batch 64",
                    metric="per sequence-token ratio",
                    value=fastest[0] / o64,
                    unit="×",
                    baseline="goal 20×",
                )
            )
        if xgr64 is not None:
            x64 = float(np.median(xgr64))
            rows += [
                dict(
                    benchmark="xgrammar BatchGrammarMatcher batch 64 (fill + accept)",
                    metric="median",
                    value=x64,
                    unit="ns / sequence / token",
                    p999=_stats(xgr64)[1],
                ),
                dict(
                    benchmark="xgrammar batch 64 vs sslang batch 64",
                    metric="per sequence-token ratio",
                    value=x64 / o64,
                    unit="×",
                    baseline="goal 20×",
                ),
            ]
    return rows + notes


def _xgr_batch(xgr: Any, compiled: Any, walks: np.ndarray, steps: int) -> np.ndarray:
    """xgrammar's batched matcher over the 64 walks: per step, fill all bitmasks and accept all tokens."""
    b = len(walks)
    matchers = [xgr.GrammarMatcher(compiled) for _ in range(b)]
    batch = xgr.BatchGrammarMatcher()
    bitmask = xgr.allocate_token_bitmask(b, compiled.tokenizer_info.vocab_size)
    cols = [walks[:, t].tolist() for t in range(steps + 1)]
    times = np.empty(steps, dtype=np.int64)
    clock = time.perf_counter_ns
    for t in range(1, steps + 1):
        t0 = clock()
        batch.batch_fill_next_token_bitmask(matchers, bitmask)
        batch.batch_accept_token(matchers, cols[t])
        times[t - 1] = clock() - t0
    return times / b


def _differs(bitmask: np.ndarray, auto: Automaton, state: int) -> int:
    """1 when an engine's bitmask differs from the automaton's grammar mask (STOP as end of grammar)."""
    got = np.unpackbits(np.ascontiguousarray(bitmask).view(np.uint8), bitorder="little")[: auto.vocab_size]
    want = np.unpackbits(auto.allowed[state], bitorder="little")[: auto.vocab_size]
    return int(not (got.astype(bool) == want.astype(bool)).all())


def run(quick: bool = False) -> list[dict]:
    return bench_build(quick) + bench_steps(quick) + bench_overhead(quick) + bench_engines(quick)
