"""3DFA's instruction conditioning (``use_language``) with a from-scratch text encoder.

The authors encode the instruction with a frozen CLIP text model and feed its token features twice:
the scene tokens attend to them (vision-language attention, before density sampling) and the
trajectory tokens attend to them before their cross-attention to the scene. Both paths are kept
here; only the text features differ, because no CLIP text weights are ever downloaded (and this
package does not depend on ``transformers``): the instruction is split into lower-case words, each
word is hashed (CRC-32) into a fixed vocabulary, and learned embeddings + positions go through a
small transformer encoder trained with the policy. The hash needs no vocabulary file, so a
checkpoint is self-contained and any new instruction has an encoding (unseen words share buckets
with other words, which is harmless for the few instructions of a multi-task set).
"""

import re
import zlib

import torch
from torch import Tensor, nn

START_TOKEN = 1  # every instruction begins with it, so even an empty one has a key to attend to
_WORD = re.compile(r"[a-z0-9]+")


def instruction_words(text: str) -> list[str]:
    """Lower-cased runs of letters and digits: "Open the drawer!" -> ["open", "the", "drawer"]."""
    return _WORD.findall(text.lower())


def word_id(word: str, vocab_size: int) -> int:
    """A word's token id in 2 .. vocab_size - 1 (0 is padding, 1 the start token): CRC-32 modulo the rest."""
    return 2 + zlib.crc32(word.encode("utf-8")) % (vocab_size - 2)


def tokenize_instructions(texts: list[str], vocab_size: int, max_tokens: int) -> tuple[Tensor, Tensor]:
    """-> token ids (B, L) and a padding mask (B, L), True where padded; L <= max_tokens, words past it dropped."""
    rows = [[START_TOKEN] + [word_id(w, vocab_size) for w in instruction_words(t)] for t in texts]
    rows = [r[:max_tokens] for r in rows]
    length = max(len(r) for r in rows)
    ids = torch.zeros(len(rows), length, dtype=torch.long)
    for i, r in enumerate(rows):
        ids[i, : len(r)] = torch.tensor(r)
    return ids, ids == 0


def batch_instructions(batch: dict, batch_size: int) -> list[str]:
    """The frame's ``task`` strings (LeRobot datasets and lerobot-eval both put them there) for B samples."""
    if "task" not in batch:
        raise ValueError(
            "use_language=true needs the instruction under 'task' (a string per sample, as LeRobot datasets and "
            f"lerobot-eval provide it); batch keys: {sorted(batch)}"
        )
    task = batch["task"]
    if isinstance(task, str):
        return [task] * batch_size
    task = list(task)
    if len(task) == 1 and batch_size > 1:
        task = task * batch_size
    if len(task) != batch_size or not all(isinstance(t, str) for t in task):
        raise ValueError(f"'task': expected {batch_size} strings, got {task!r}")
    return task


class InstructionEncoder(nn.Module):
    """Instructions -> token features (B, L, dim) and their padding mask (B, L)."""

    def __init__(
        self, dim: int, num_heads: int, vocab_size: int, max_tokens: int, num_layers: int, dropout: float
    ):
        super().__init__()
        self.vocab_size, self.max_tokens = vocab_size, max_tokens
        self.token = nn.Embedding(vocab_size, dim, padding_idx=0)
        self.position = nn.Embedding(max_tokens, dim)
        layer = nn.TransformerEncoderLayer(dim, num_heads, 4 * dim, dropout, batch_first=True)
        self.encoder = (
            nn.TransformerEncoder(layer, num_layers, enable_nested_tensor=False) if num_layers else None
        )

    def forward(self, texts: list[str]) -> tuple[Tensor, Tensor]:
        ids, pad = tokenize_instructions(texts, self.vocab_size, self.max_tokens)
        ids, pad = ids.to(self.token.weight.device), pad.to(self.token.weight.device)
        x = self.token(ids) + self.position.weight[None, : ids.shape[1]]
        if self.encoder is not None:
            x = self.encoder(x, src_key_padding_mask=pad)
        return x, pad


class LanguageAttention(nn.Module):
    """Tokens (B, N, dim) attend to instruction features: post-norm residual attention + FFN layers, no
    positional encoding on the instruction side (the authors' vision-language / trajectory-language attention)."""

    def __init__(self, num_layers: int, dim: int, num_heads: int, dropout: float):
        super().__init__()
        self.attn = nn.ModuleList(
            nn.MultiheadAttention(dim, num_heads, dropout=dropout, batch_first=True)
            for _ in range(num_layers)
        )
        self.norm1 = nn.ModuleList(nn.LayerNorm(dim) for _ in range(num_layers))
        self.ff = nn.ModuleList(
            nn.Sequential(nn.Linear(dim, 4 * dim), nn.ReLU(), nn.Dropout(dropout), nn.Linear(4 * dim, dim))
            for _ in range(num_layers)
        )
        self.norm2 = nn.ModuleList(nn.LayerNorm(dim) for _ in range(num_layers))
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: Tensor, text: Tensor, text_pad: Tensor) -> Tensor:
        for attn, norm1, ff, norm2 in zip(self.attn, self.norm1, self.ff, self.norm2, strict=True):
            x = norm1(x + self.dropout(attn(x, text, text, key_padding_mask=text_pad, need_weights=False)[0]))
            x = norm2(x + self.dropout(ff(x)))
        return x
