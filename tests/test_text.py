"""Text encoders: one interface, minilm offline, CLIP tokenizer/tower, small, text-free."""
from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from t2s.models.text import (CLIPTextEncoder, CLIPTextTransformer, CLIPTokenizer, TextFeatures,
                             build_text_encoder, clip_vocab_path)

torch.set_num_threads(1)
PROMPTS = ["the red car parked on the left", "a pedestrian walking towards us quickly"]
TINY = dict(width=32, layers=2, heads=4, embed_dim=24)  # a tiny CLIP tower for fast tests


def _check_interface(f: TextFeatures, B: int, C: int):
    assert f.tokens.dim() == 3 and f.tokens.shape[0] == B and f.tokens.shape[2] == C
    assert f.pad_mask.shape == f.tokens.shape[:2] and f.pad_mask.dtype == torch.bool
    assert f.global_.shape == (B, C)
    assert (~f.pad_mask).any(1).all()  # at least one valid token per prompt


# ------------------------------------------------------------------------------------ minilm
@pytest.fixture(scope="module")
def minilm():
    os.environ["HF_HUB_OFFLINE"] = "1"
    return build_text_encoder("minilm", 32)


def test_minilm_offline_interface(minilm):
    f = minilm(PROMPTS + [""])
    _check_interface(f, 3, 32)
    enc = minilm.tokenizer(PROMPTS + [""], padding=True, return_tensors="pt")
    assert torch.equal(f.pad_mask, enc["attention_mask"] == 0)
    assert int((~f.pad_mask[2]).sum()) == 2  # [CLS] [SEP] of the empty prompt
    assert not torch.allclose(f.global_[0], f.global_[1], atol=1e-3)
    valid = (~f.pad_mask).float().unsqueeze(-1)
    assert torch.allclose(f.global_, (f.tokens * valid).sum(1) / valid.sum(1), atol=1e-5)


def test_minilm_equals_sentence_transformers_pooling(minilm):
    from sentence_transformers import SentenceTransformer

    from t2s.models.text import minilm_model_path

    st = SentenceTransformer(str(minilm_model_path()), device="cpu", local_files_only=True)
    ref = torch.as_tensor(st.encode(PROMPTS, convert_to_numpy=True))  # mean pool + L2 normalise
    hidden, pad = minilm._encode(PROMPTS)
    valid = (~pad).float().unsqueeze(-1)
    ours = torch.nn.functional.normalize((hidden * valid).sum(1) / valid.sum(1), dim=-1)
    assert torch.allclose(ours, ref, atol=1e-4)


def test_minilm_frozen_by_default_and_cache(minilm):
    assert not any(p.requires_grad for p in minilm.model.parameters())
    minilm.train()
    assert not minilm.model.training  # frozen transformer stays in eval mode (no dropout)
    minilm(PROMPTS).global_.sum().backward()
    assert minilm.proj.weight.grad is not None
    cached = type(minilm)(out_dim=32, cache_size=8)
    cached.proj.load_state_dict(minilm.proj.state_dict())
    a = cached(PROMPTS[::-1] + PROMPTS[:1])
    b = cached(PROMPTS[::-1] + PROMPTS[:1])  # second call from the cache
    ref = minilm(PROMPTS[::-1] + PROMPTS[:1])
    assert torch.allclose(a.global_, ref.global_, atol=1e-5) and torch.equal(a.global_, b.global_)
    assert len(cached._cache) == 2


@pytest.mark.slow
def test_minilm_finetune_trains_transformer():
    enc = build_text_encoder("minilm", 16, finetune=True)
    enc(PROMPTS).global_.sum().backward()
    grads = [p.grad for p in enc.model.parameters()]
    assert all(g is not None for g in grads) and any(g.abs().sum() > 0 for g in grads)


# -------------------------------------------------------------------------------------- clip
@pytest.fixture(scope="module")
def tok():
    return CLIPTokenizer()


def test_clip_tokenizer_known_string(tok):
    ids = tok(["a photo of a cat"])
    assert ids.shape == (1, 77) and ids.dtype == torch.int64
    assert ids[0, :7].tolist() == [49406, 320, 1125, 539, 320, 2368, 49407]
    assert ids[0, 7:].eq(0).all()
    # the ids are whole-word entries of the vocabulary built from the merges file
    assert [tok.decoder[i] for i in (320, 1125, 539, 2368)] == ["a</w>", "photo</w>", "of</w>", "cat</w>"]
    assert tok.vocab_size == 49408 and tok.decoder[49406] == "<start_of_text>"


def test_clip_tokenizer_bpe_pieces_and_cleaning(tok):
    ids = tok.encode("Pedestrians")
    pieces = [tok.decoder[i] for i in ids]
    assert "".join(pieces).replace("</w>", "") == "pedestrians" and pieces[-1].endswith("</w>")
    assert tok.encode("A  Photo\n of &amp;") == tok.encode("a photo of &")
    assert tok.decode(tok.encode("the moving cyclist")) == "the moving cyclist"
    long = tok(["car " * 200])[0]
    assert long.shape == (77,) and long[-1] == 49407 and long[0] == 49406


def test_clip_tokenizer_equals_open_clip_reference(tok):
    # open_clip's own tokenizer module, loaded from its file (importing open_clip fails)
    path = clip_vocab_path().parent / "tokenizer.py"
    spec = importlib.util.spec_from_file_location("_open_clip_tokenizer_ref", path)
    ref_mod = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(ref_mod)
    except Exception as exc:  # pragma: no cover - depends on the installed package
        pytest.skip(f"open_clip's tokenizer module cannot be loaded on its own: {exc}")
    ref = ref_mod.SimpleTokenizer()
    texts = ["a photo of a cat", "The red car, moving at 3.5 m/s to the LEFT!!", "café naïve — 日本語 🚗",
             "  the cyclist's bike isn't   parked &amp; ", "", "x" * 300]
    assert torch.equal(tok(texts), ref(texts))


def test_clip_without_checkpoint_names_the_option(tmp_path):
    with pytest.raises(ValueError, match="clip_checkpoint"):
        build_text_encoder("clip", 32)
    with pytest.raises(FileNotFoundError, match="clip_checkpoint.*missing.pt"):
        build_text_encoder("clip", 32, clip_checkpoint=tmp_path / "missing.pt")


def test_clip_tower_keys_match_open_clip_vit_b32():
    sd = CLIPTextTransformer().state_dict()
    exp = {"token_embedding.weight": (49408, 512), "positional_embedding": (77, 512),
           "ln_final.weight": (512,), "ln_final.bias": (512,), "text_projection": (512, 512)}
    for i in range(12):
        p = f"transformer.resblocks.{i}."
        exp.update({p + "ln_1.weight": (512,), p + "ln_1.bias": (512,),
                    p + "attn.in_proj_weight": (1536, 512), p + "attn.in_proj_bias": (1536,),
                    p + "attn.out_proj.weight": (512, 512), p + "attn.out_proj.bias": (512,),
                    p + "ln_2.weight": (512,), p + "ln_2.bias": (512,),
                    p + "mlp.c_fc.weight": (2048, 512), p + "mlp.c_fc.bias": (2048,),
                    p + "mlp.c_proj.weight": (512, 2048), p + "mlp.c_proj.bias": (512,)})
    assert {k: tuple(v.shape) for k, v in sd.items()} == exp
    # 25,296,896 token + 39,424 position + 12 x 3,152,384 blocks + 1,024 ln + 262,144 projection
    assert sum(v.numel() for v in sd.values()) == 63_428_096


def test_clip_attention_equals_torch_multihead_attention():
    from t2s.models.text import _SelfAttention

    torch.manual_seed(0)
    ours, ref = _SelfAttention(32, 4), torch.nn.MultiheadAttention(32, 4, batch_first=True)
    ours.load_state_dict(ref.state_dict())  # same parameter names
    x = torch.randn(2, 9, 32)
    causal = torch.triu(torch.full((9, 9), float("-inf")), 1)
    assert torch.allclose(ours(x), ref(x, x, x, attn_mask=causal, need_weights=False)[0], atol=1e-5)


def test_clip_checkpoint_round_trip_and_semantics(tmp_path):
    torch.manual_seed(0)
    src = CLIPTextTransformer(**TINY)
    sd = {k: v for k, v in src.state_dict().items()}
    sd.update({"visual.conv1.weight": torch.zeros(4, 3, 2, 2), "logit_scale": torch.tensor(4.6)})
    path = tmp_path / "open_clip_tiny.pt"
    torch.save({"state_dict": sd}, path)
    enc = build_text_encoder("clip", 16, clip_checkpoint=path, **TINY)
    for k, v in src.state_dict().items():
        assert torch.equal(enc.tower.state_dict()[k], v), k
    assert not any(p.requires_grad for p in enc.tower.parameters())

    f = enc(["a photo of a cat", "the moving cyclist on the right side"])
    _check_interface(f, 2, 16)
    assert f.pad_mask.shape[1] == 9 and f.pad_mask[0].tolist() == [False] * 7 + [True] * 2  # trimmed
    ids = enc.tokenizer(["a photo of a cat"])
    tokens, glob = src.eval()(ids)  # full 77 columns
    assert torch.allclose(enc.proj_tokens(tokens[:, :7]), f.tokens[:1, :7], atol=1e-5)  # trim is exact
    assert torch.allclose(enc.proj_global(tokens[0, 6] @ src.text_projection), f.global_[0], atol=1e-5)
    # causal: changing a later word leaves earlier token features unchanged
    t1, _ = src(enc.tokenizer(["a photo of a cat"]))
    t2, _ = src(enc.tokenizer(["a photo of a dog"]))
    assert torch.allclose(t1[0, :5], t2[0, :5], atol=1e-6) and not torch.allclose(t1[0, 5], t2[0, 5])

    sd["transformer.resblocks.0.attn.in_proj_weight"] = torch.zeros(3, 3)
    torch.save(sd, path)
    with pytest.raises(ValueError, match="clip_checkpoint.*another shape"):
        build_text_encoder("clip", 16, clip_checkpoint=path, **TINY)


def test_clip_random_init_is_explicit_and_finetunable():
    enc = build_text_encoder("clip", 8, random_init=True, finetune=True, **TINY)
    enc(PROMPTS).global_.sum().backward()
    assert enc.tower.token_embedding.weight.grad is not None
    assert isinstance(enc, CLIPTextEncoder)


# ------------------------------------------------------------------------------ small, none
def test_small_deterministic_and_trainable():
    torch.manual_seed(0)
    a = build_text_encoder("small", 16, width=32).eval()
    torch.manual_seed(0)
    b = build_text_encoder("small", 16, width=32).eval()
    fa, fb = a(PROMPTS + [""]), b(PROMPTS + [""])
    _check_interface(fa, 3, 16)
    assert torch.equal(fa.tokens, fb.tokens) and torch.equal(fa.global_, fb.global_)
    assert int((~fa.pad_mask[2]).sum()) == 1  # the empty prompt is one valid token
    assert not torch.allclose(fa.global_[0], fa.global_[1])
    assert torch.equal(a.ids(["Left, left"])[0, 0], a.ids(["left"])[0, 0])  # lower-cased words
    a.train()
    a(PROMPTS).global_.sum().backward()
    used = a.ids(PROMPTS)[..., 0].flatten()
    assert a.emb_a.weight.grad[used].abs().sum() > 0 and a.emb_b.weight.grad is not None
    assert all(p.grad is not None for p in a.encoder.parameters())


def test_small_ids_do_not_depend_on_hash_seed():
    code = ("from t2s.models.text import SmallTextEncoder as S; "
            "print(S(out_dim=4, width=8).ids(['the moving cyclist, 12.5 m ahead']).tolist())")
    from t2s.models.text import SmallTextEncoder

    here = str(SmallTextEncoder(out_dim=4, width=8).ids(["the moving cyclist, 12.5 m ahead"]).tolist())
    seed = "1" if os.environ.get("PYTHONHASHSEED") != "1" else "2"  # another seed than this process
    env = dict(os.environ, PYTHONHASHSEED=seed)
    there = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                           check=True, cwd=Path(__file__).resolve().parents[1]).stdout.strip()
    assert there == here


def test_none_is_prompt_independent():
    enc = build_text_encoder("none", 16)
    f1, f2 = enc(PROMPTS), enc(["something else entirely", ""])
    _check_interface(f1, 2, 16)
    assert f1.tokens.shape == (2, 1, 16) and not f1.pad_mask.any()
    for x, y in zip((f1.tokens, f1.pad_mask, f1.global_), (f2.tokens, f2.pad_mask, f2.global_)):
        assert torch.equal(x, y)
    assert list(enc.parameters()) == []


def test_bad_inputs():
    with pytest.raises(ValueError, match="unknown text encoder"):
        build_text_encoder("bert", 16)
    enc = build_text_encoder("small", 8, width=16)
    with pytest.raises(TypeError, match="list of prompts"):
        enc("a single string")
    with pytest.raises(TypeError, match="prompt 1"):
        enc(["ok", 3])
