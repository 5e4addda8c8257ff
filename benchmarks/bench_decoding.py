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

import time
from typing import Any

import numpy as np

from sslang import available_extensions, load_language
from sslang.automaton import Automaton, build_automaton
from sslang.tokenizer import Tokenizer

FULL = tuple(available_extensions())


def _stats(ns: np.ndarray) -> tuple[float, float, float]:
    return float(np.median(ns)), float(np.percentile(ns, 99.9)), float(ns.max())


def _walks(auto: Automaton, batch: int, length: int, seed: int) -> np.ndarray:
    """Valid token sequences (budget and references respected), long: STOP is rarely chosen early."""
    rng = np.random.default_rng(seed)
    b = auto.start(batch, length, backend="numpy")
    out = np.full((batch, length), auto.tokenizer.pad, dtype=np.int64)
    out[:, 0] = auto.tokenizer.start
    for t in range(1, length):
        m = b.mask()
        score = rng.random(m.shape)
        score[:, auto.tokenizer.stop] *= 0.05  # STOP when it is the only choice, rarely otherwise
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


def _time_batch(auto: Automaton, walks: np.ndarray, backend: str, steps: int) -> np.ndarray:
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
    times = np.empty(steps, dtype=np.int64)
    clock = time.perf_counter_ns
    done = 0
    while done < steps:
        batch = auto.start(b_size, length, backend=backend)
        for t in range(1, length):
            if done == steps:
                break
            t0 = clock()
            batch.apply(logits, out=out)
            batch.advance(seqs[:, t])
            times[done] = clock() - t0
            done += 1
    return times / b_size


def _time_cursor(auto: Automaton, walks: np.ndarray, steps: int) -> np.ndarray:
    packed = _packed_rows(auto)
    buf = np.empty(packed.shape[1], dtype=np.int32)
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
                buf[:] = packed[cur.row()]  # a filled bitmask, as the grammar engines produce
                cur.advance(t)
                times[done] = clock() - t0
                done += 1
            if done == steps:
                break
    return times


def _time_batch_bits(auto: Automaton, walks: np.ndarray, steps: int) -> np.ndarray:
    """numpy batch: the bitmask rows of every sequence ([B, V/32] int32) and advance: the engines' work."""
    packed = _packed_rows(auto)
    b_size, length = walks.shape
    times = np.empty(steps, dtype=np.int64)
    clock = time.perf_counter_ns
    done = 0
    while done < steps:
        batch = auto.start(b_size, length, backend="numpy")
        for t in range(1, length):
            if done == steps:
                break
            t0 = clock()
            packed[batch.row()]
            batch.advance(walks[:, t])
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
    ]
    try:
        import torch  # noqa: F401
    except ImportError:
        configs = [c for c in configs if c[0] != "torch"]
    for backend, b, steps in configs:
        ns = _time_cursor(auto, walks, steps) if backend == "cursor" else _time_batch(auto, walks[:b], backend, steps)
        med, p999, mx = _stats(ns)
        name = f"mask + advance, {backend}, batch {b}"
        seq_steps = steps * b
        for metric, value in (("median", med), ("p99.9", p999), ("max", mx)):
            rows.append(
                dict(
                    benchmark=name,
                    metric=metric,
                    value=value,
                    unit="ns / sequence / token",
                    baseline="goal 1000 ns at batch 64" if b == 64 else None,
                    ratio=1000.0 / value if b == 64 else None,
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
    (llguidance 1.9 stopped after the first token with multi-byte one-character tokens)."""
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
    """llguidance's Lark dialect."""

    def item(x: Any) -> str:
        if isinstance(x, str):
            return x
        return "/" + "|".join(f"{a}[{b}]" for a, b in _groups(x)) + "/"

    return "\n".join(
        f"{name}: " + " | ".join(" ".join(item(x) for x in a) for a in alts) for name, alts in rules.items()
    )


def bench_engines(quick: bool) -> list[dict]:
    auto = build_automaton(load_language(FULL), "native")
    tok = auto.tokenizer
    v = auto.vocab_size
    vocab = [_token_string(i) for i in range(v)]
    rules = grammar_rules(auto)
    walks = _walks(auto, 64, 300 if quick else tok.max_length, seed=2)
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

        def xgr_run(seq: list[int], before: np.ndarray | None) -> tuple[list[int], int]:
            m = xgr.GrammarMatcher(compiled)
            times, bad = [], 0
            clock = time.perf_counter_ns
            for k, t in enumerate(seq[1:]):
                t0 = clock()
                m.fill_next_token_bitmask(bitmask)
                if t != tok.stop:
                    m.accept_token(t)
                times.append(clock() - t0)
                if before is not None:
                    bad += _differs(bitmask.numpy()[0], auto, int(before[k]))
            return times, bad

        engines["xgrammar"] = (xgr_run, compile_s)
    except Exception as e:
        notes.append(dict(benchmark="xgrammar", metric="unavailable", value=None, unit=str(e)[:80]))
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

        def llg_run(seq: list[int], before: np.ndarray | None) -> tuple[list[int], int]:
            m = llguidance.LLMatcher(lltok, grammar)
            times, bad = [], 0
            clock = time.perf_counter_ns
            for k, t in enumerate(seq[1:]):
                t0 = clock()
                lgnp.fill_next_token_bitmask(m, lbits)
                m.consume_token(t)
                times.append(clock() - t0)
                if before is not None:
                    bad += _differs(lbits[0], auto, int(before[k]))
            return times, bad

        engines["llguidance"] = (llg_run, compile_s)
    except Exception as e:
        notes.append(dict(benchmark="llguidance", metric="unavailable", value=None, unit=str(e)[:80]))

    seqs = [w[: int(np.flatnonzero(w == tok.stop)[0]) + 1].tolist() for w in walks]
    ours = _time_cursor(auto, walks, sum(len(s) - 1 for s in seqs))
    ours64 = _time_batch_bits(auto, walks, 300 if quick else 20_000) if len(walks) == 64 else None
    ours_med = float(np.median(ours))
    rows = [
        dict(
            benchmark="sslang Cursor on the engines' walks",
            metric="median",
            value=ours_med,
            unit="ns / token",
            steps=len(ours),
        )
    ]
    if ours64 is not None:
        rows.append(
            dict(
                benchmark="sslang numpy batch 64 (bitmask rows + advance)",
                metric="median",
                value=float(np.median(ours64)),
                unit="ns / sequence / token",
            )
        )
    for name, (run_engine, compile_s) in engines.items():
        all_times, bad = [], 0
        for i, seq in enumerate(seqs):
            # Masks compared on the first walks (the state before each token), timed on all.
            times, b = run_engine(seq, auto.trace(seq)[:-1] if i < 4 else None)
            if quick and i >= 8:
                break
            all_times += times
            bad += b
        med, p999, mx = _stats(np.array(all_times, dtype=np.float64))
        rows += [
            dict(
                benchmark=f"{name} mask + advance",
                metric="median",
                value=med,
                unit="ns / token",
                baseline="sslang Cursor",
                ratio=med / ours_med,
                steps=len(all_times),
            ),
            dict(benchmark=f"{name} mask + advance", metric="p99.9", value=p999, unit="ns / token"),
            dict(benchmark=f"{name} mask + advance", metric="max", value=mx, unit="ns / token"),
            dict(benchmark=f"{name} grammar compile", metric="once", value=compile_s * 1e3, unit="ms"),
            dict(
                benchmark=f"{name} masks equal to sslang's grammar masks",
                metric="differing steps",
                value=bad,
                unit="steps",
            ),
        ]
        if ours64 is not None:
            rows.append(
                dict(
                    benchmark=f"{name} vs sslang batch 64",
                    metric="per sequence-token ratio",
                    value=med / float(np.median(ours64)),
                    unit="×",
                    baseline="goal 20×",
                )
            )
    return rows + notes


def _differs(bitmask: np.ndarray, auto: Automaton, state: int) -> int:
    """1 when an engine's bitmask differs from the automaton's grammar mask (STOP as end of grammar)."""
    got = np.unpackbits(np.ascontiguousarray(bitmask).view(np.uint8), bitorder="little")[: auto.vocab_size]
    want = np.unpackbits(auto.allowed[state], bitorder="little")[: auto.vocab_size]
    return int(not (got.astype(bool) == want.astype(bool)).all())


def run(quick: bool = False) -> list[dict]:
    return bench_build(quick) + bench_steps(quick) + bench_overhead(quick) + bench_engines(quick)
