"""Instruction encoders: a frozen text feature, then a trained Linear projection to 32-d.

- `HashedTextEncoder` (default, built in): a signed feature-hashing bag of word unigrams, word bigrams and character
  3/4-grams of the lower-cased instruction, hashed with BLAKE2b (stable across processes and machines, unlike
  Python's salted `hash`), L2-normalised.  Deterministic; two instructions get different features unless they
  have the same words in the same order.
- `ClipTextEncoder`: CLIP ViT-B/32's sentence feature (512-d), loaded only from a local path (never downloaded)
  through the `clip` or `open_clip` package, whichever is installed.  Neither is a dependency of this project.

`LanguageEncoder` holds one of them and the projection; raw features are cached per instruction string.
"""

from __future__ import annotations

import hashlib
import os
import re
from typing import Sequence

import torch
from torch import nn

from .config import ImagineConfig

__all__ = ["TextFeaturizer", "HashedTextEncoder", "ClipTextEncoder", "LanguageEncoder", "ClipUnavailableError"]


class ClipUnavailableError(RuntimeError):
    """CLIP was asked for but its weights or its package are not available locally."""


class TextFeaturizer:
    """Frozen text -> (dim,) feature."""

    dim: int

    def __call__(self, texts: Sequence[str]) -> torch.Tensor:  # (B, dim) float32
        raise NotImplementedError


class HashedTextEncoder(TextFeaturizer):
    """Signed hashed n-gram bag of features (see the module docstring)."""

    def __init__(self, dim: int = 1024) -> None:
        self.dim = dim

    @staticmethod
    def grams(text: str) -> list[str]:
        t = " ".join(re.findall(r"[a-z0-9]+", text.lower()))
        words = t.split()
        out = [f"w:{w}" for w in words]
        out += [f"b:{a}_{b}" for a, b in zip(words, words[1:])]
        padded = f" {t} "
        for n in (3, 4):
            out += [f"c{n}:{padded[i:i + n]}" for i in range(len(padded) - n + 1)]
        return out or ["<empty>"]

    def encode_one(self, text: str) -> torch.Tensor:
        v = torch.zeros(self.dim, dtype=torch.float64)
        for g in self.grams(text):
            h = int.from_bytes(hashlib.blake2b(g.encode("utf-8"), digest_size=8).digest(), "little")
            v[h % self.dim] += 1.0 if (h >> 63) & 1 else -1.0
        n = v.norm()
        return (v / n if n > 0 else v).float()

    def __call__(self, texts: Sequence[str]) -> torch.Tensor:
        return torch.stack([self.encode_one(t) for t in texts])


class ClipTextEncoder(TextFeaturizer):
    """CLIP ViT-B/32 text tower from local weights; clear errors when they or the package are missing."""

    dim = 512

    def __init__(self, path: str | None) -> None:
        if not path:
            raise ClipUnavailableError('language="clip" needs clip_path: a local file with CLIP ViT-B/32 weights')
        path = os.path.expanduser(path)
        if not os.path.exists(path):
            raise ClipUnavailableError(
                f"CLIP ViT-B/32 weights not found at clip_path={path!r}; nothing is downloaded. Put the weights "
                "there, or use the built-in encoder (language='hashed').")
        self.path = path
        try:
            import clip  # type: ignore[import-not-found]

            model, _ = clip.load(path, device="cpu", jit=False)
            self._model = model.eval()
            self._tokenize = clip.tokenize
            return
        except ImportError:
            pass
        try:
            import open_clip  # type: ignore[import-not-found]

            model, _, _ = open_clip.create_model_and_transforms("ViT-B-32", pretrained=path)
            self._model = model.eval()
            self._tokenize = open_clip.get_tokenizer("ViT-B-32")
            return
        except ImportError:
            pass
        raise ClipUnavailableError(
            f"CLIP weights exist at {path!r} but neither the `clip` nor the `open_clip` package is installed; install "
            "one of them (`pip install open_clip_torch`), or use language='hashed'.")

    @torch.no_grad()
    def __call__(self, texts: Sequence[str]) -> torch.Tensor:
        tokens = self._tokenize(list(texts))
        return self._model.encode_text(tokens).float()


class LanguageEncoder(nn.Module):
    """texts -> (B, lang_dim): frozen featurizer (cached per string) + trained Linear."""

    def __init__(self, cfg: ImagineConfig) -> None:
        super().__init__()
        if cfg.language == "clip":
            self.featurizer: TextFeaturizer = ClipTextEncoder(cfg.clip_path)
        else:
            self.featurizer = HashedTextEncoder(cfg.hash_dim)
        self.proj = nn.Linear(self.featurizer.dim, cfg.lang_dim)
        self._cache: dict[str, torch.Tensor] = {}

    def raw(self, texts: Sequence[str]) -> torch.Tensor:
        missing = [t for t in dict.fromkeys(texts) if t not in self._cache]
        if missing:
            for t, f in zip(missing, self.featurizer(missing)):
                self._cache[t] = f.detach().cpu()
        return torch.stack([self._cache[t] for t in texts])

    def forward(self, texts: Sequence[str]) -> torch.Tensor:
        dev = self.proj.weight.device
        return self.proj(self.raw(texts).to(dev))
