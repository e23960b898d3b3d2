#!/usr/bin/env python3
"""An independent reference for all-MiniLM-L6-v2 sentence embeddings, in plain numpy.

Reads the same Hugging Face folder the Rust code loads (vocab.txt, config.json,
model.safetensors), tokenises with BERT's basic + WordPiece rules (lower case, accents
stripped, punctuation split; exact for plain ASCII text), runs the BERT encoder, mean-pools
over the attention mask and L2-normalises, as sentence-transformers does for this model.
Prints one JSON list of vectors, one per sentence given on the command line.

    python3 scripts/check_minilm.py MODEL_DIR "a red sofa" "go to the kitchen"
"""
import json
import math
import struct
import sys
import unicodedata

import numpy as np


def load_safetensors(path):
    with open(path, "rb") as f:
        n = struct.unpack("<Q", f.read(8))[0]
        header = json.loads(f.read(n))
        data = f.read()
    out = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        dtype = {"F32": "<f4", "I64": "<i8"}[info["dtype"]]
        a, b = info["data_offsets"]
        out[name] = np.frombuffer(data[a:b], dtype=dtype).reshape(info["shape"])
    return out


def basic_tokens(text):
    text = unicodedata.normalize("NFD", text.lower())
    text = "".join(c for c in text if unicodedata.category(c) != "Mn")
    out, word = [], ""
    for c in text:
        if c.isspace():
            if word:
                out.append(word)
            word = ""
        elif unicodedata.category(c).startswith("P") or c in "$+<=>^`|~":
            if word:
                out.append(word)
            out.append(c)
            word = ""
        else:
            word += c
    if word:
        out.append(word)
    return out


def wordpiece(word, vocab):
    pieces, start = [], 0
    while start < len(word):
        end = len(word)
        while end > start:
            piece = word[start:end] if start == 0 else "##" + word[start:end]
            if piece in vocab:
                break
            end -= 1
        if end == start:
            return ["[UNK]"]
        pieces.append(piece)
        start = end
    return pieces


def layer_norm(x, w, b, eps):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * w + b


def gelu(x):
    erf = np.vectorize(math.erf)
    return 0.5 * x * (1.0 + erf(x / math.sqrt(2.0)))


def encode(model_dir, sentence):
    cfg = json.load(open(f"{model_dir}/config.json"))
    vocab = {w.rstrip("\n"): i for i, w in enumerate(open(f"{model_dir}/vocab.txt", encoding="utf-8"))}
    t = load_safetensors(f"{model_dir}/model.safetensors")
    tokens = ["[CLS]"] + [p for w in basic_tokens(sentence) for p in wordpiece(w, vocab)] + ["[SEP]"]
    ids = np.array([vocab[x] for x in tokens])
    eps = cfg["layer_norm_eps"]
    x = (
        t["embeddings.word_embeddings.weight"][ids]
        + t["embeddings.position_embeddings.weight"][: len(ids)]
        + t["embeddings.token_type_embeddings.weight"][0]
    )
    x = layer_norm(x, t["embeddings.LayerNorm.weight"], t["embeddings.LayerNorm.bias"], eps)
    heads = cfg["num_attention_heads"]
    hd = cfg["hidden_size"] // heads
    for i in range(cfg["num_hidden_layers"]):
        p = f"encoder.layer.{i}."
        lin = lambda name, v: v @ t[p + name + ".weight"].T + t[p + name + ".bias"]
        q = lin("attention.self.query", x).reshape(-1, heads, hd).transpose(1, 0, 2)
        k = lin("attention.self.key", x).reshape(-1, heads, hd).transpose(1, 0, 2)
        v = lin("attention.self.value", x).reshape(-1, heads, hd).transpose(1, 0, 2)
        s = q @ k.transpose(0, 2, 1) / math.sqrt(hd)
        s = np.exp(s - s.max(-1, keepdims=True))
        s /= s.sum(-1, keepdims=True)
        ctx = (s @ v).transpose(1, 0, 2).reshape(len(ids), -1)
        x = layer_norm(
            x + lin("attention.output.dense", ctx),
            t[p + "attention.output.LayerNorm.weight"],
            t[p + "attention.output.LayerNorm.bias"],
            eps,
        )
        h = gelu(lin("intermediate.dense", x))
        x = layer_norm(x + lin("output.dense", h), t[p + "output.LayerNorm.weight"], t[p + "output.LayerNorm.bias"], eps)
    m = x.mean(0)
    return (m / np.linalg.norm(m)).tolist()


if __name__ == "__main__":
    print(json.dumps([encode(sys.argv[1], s) for s in sys.argv[2:]]))
