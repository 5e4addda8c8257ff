"""Weight-only int8 inference (``sslang.neural.quantize``, ``sslang predict --int8``): the int8
layers stay close to the float ones, every linear layer of the decoder is replaced, the KV cache
still equals the full sequence, and predict writes valid scenes with it."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")

from click.testing import CliRunner  # noqa: E402
from torch import nn  # noqa: E402

from sslang import load_language  # noqa: E402
from sslang.cli import main  # noqa: E402
from sslang.neural.checkpoint import save_checkpoint  # noqa: E402
from sslang.neural.data import toy_room  # noqa: E402
from sslang.neural.model import build_model  # noqa: E402
from sslang.neural.quantize import Int8Linear, quantize_int8  # noqa: E402


@pytest.mark.parametrize(
    ("n_in", "n_out", "bias", "lead"),
    [
        (128, 2010, True, (1,)),  # the kernel's path (a width that is a multiple of 32), one row
        (512, 64, False, (3, 7)),  # batch and positions
        (33, 5, True, (4,)),  # a width the kernel cannot take: dequantized weights instead
    ],
)
def test_an_int8_layer_is_within_rounding_of_the_float_one(n_in, n_out, bias, lead):
    torch.manual_seed(0)
    lin = nn.Linear(n_in, n_out, bias=bias)
    q = Int8Linear.from_linear(lin)
    # every weight is within one step of its row's scale
    w = q.weight_int8.float() * q.scales.float()[:, None]
    assert bool(((w - lin.weight.detach()).abs() <= q.scales.float()[:, None]).all())
    x = torch.randn(*lead, n_in)
    ref = lin(x).detach()
    with torch.no_grad():
        y = q(x)
    assert y.shape == ref.shape and y.dtype == torch.float32
    assert float((y - ref).abs().max() / ref.abs().max()) < 0.02
    assert not torch.equal(y, ref)  # it did round


def test_every_linear_layer_of_the_decoder_is_replaced():
    lang = load_language()
    model = build_model("tiny", lang.tokenizer("native")).eval()
    n = sum(isinstance(m, nn.Linear) for m in model.decoder.modules())
    assert quantize_int8(model.decoder) == n > 0
    assert not any(isinstance(m, nn.Linear) for m in model.decoder.modules())
    assert sum(isinstance(m, Int8Linear) for m in model.decoder.modules()) == n


def test_the_cache_still_equals_the_full_sequence_with_int8_weights():
    lang = load_language()
    torch.manual_seed(0)
    model = build_model("tiny", lang.tokenizer("native")).eval()
    dec = model.decoder
    quantize_int8(dec)
    mem, mask = torch.randn(2, 9, dec.token_embedding.weight.shape[1]), torch.ones(2, 9, dtype=torch.bool)
    tokens = torch.randint(0, dec.token_embedding.num_embeddings, (2, 12))
    slots = torch.randint(0, dec.slot_embedding.num_embeddings, (2, 12))
    with torch.no_grad():
        full = dec(tokens, slots, mem, mask)
        cache = dec.new_cache(mem, mask)
        steps = torch.cat([dec.step(tokens[:, i : i + 1], slots[:, i : i + 1], cache) for i in range(12)], 1)
    assert torch.allclose(steps, full, atol=1e-4)


def test_predict_int8_writes_valid_scenes_and_says_so(tmp_path):
    lang = load_language()
    tok = lang.tokenizer("native")
    torch.manual_seed(0)
    model = build_model("tiny", tok)
    with torch.no_grad():
        model.decoder.head[-1].bias[tok.stop] = -1e4  # untrained: write entities until the cap
    ckpt = tmp_path / "tiny.safetensors"
    save_checkpoint(ckpt, model, lang, step=1)
    toy_room(tmp_path / "rooms" / "a", 4.0, 3.0, door=True, seed=1)
    toy_room(tmp_path / "rooms" / "b", 5.0, 3.5, seed=2)
    out = tmp_path / "preds"
    args = ["predict", tmp_path / "rooms", "-o", out, "--model", ckpt, "--max-tokens", "80", "--int8", "-q"]
    r = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    for name in ("a", "b"):
        text = (out / f"{name}.txt").read_text()
        assert text.startswith("# predicted by sslang predict: tiny.safetensors (step 1), greedy, int8 decoder")
        assert len(lang.read_file(out / f"{name}.txt")) > 0
    # on another device the int8 kernel does not run: refused, not silently slow
    r = CliRunner().invoke(main, [str(a) for a in [*args[:-1], "--device", "cuda", "--force", "-q"]])
    assert r.exit_code == 1 and "int8 weights are for decoding on the CPU" in r.output, r.output
