"""FAST (Pertsch et al. 2025) reference for the conformance test.

Written from the published `UniversalActionProcessor` algorithm with numpy,
scipy and the Hugging Face `tokenizers` package only (no project code):
DCT-II (ortho) along time, `* scale`, `np.around`, flatten row-major, minus
the fitted minimum (clamped at 0), `chr`, byte-level BPE trained with the
full initial alphabet; decode by BPE decode, `ord`, plus the minimum,
reshape (all zeros when the length is wrong), `/ scale`, inverse DCT.

The published processor wraps the BPE in `transformers.PreTrainedTokenizerFast`
(`clean_up_tokenization_spaces=False`, no special tokens); calling the
`tokenizers` object directly gives the same ids and strings without the
transformers dependency. Inputs are converted to float64 before the DCT so
that scipy works in double precision.

Usage: fast_reference.py WORKDIR
  reads  WORKDIR/train.npy, WORKDIR/test.npy  float32 [n, H, A]
         WORKDIR/request.json  {"configs": [{name, scale, vocab_size,
                                 min_frequency}], "corrupt": {name: [[id]]}}
  writes WORKDIR/reference.json and, per config NAME,
         WORKDIR/decoded_NAME.npy, WORKDIR/corrupt_NAME.npy  float64 [m, H, A]
"""

import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy.fft import dct, idct
from tokenizers import ByteLevelBPETokenizer
from tokenizers.trainers import BpeTrainer


def fit(chunks, scale, vocab_size, min_frequency):
    dct_tokens = [dct(a, axis=0, norm="ortho").flatten() for a in chunks]
    rounded = np.around(np.concatenate(dct_tokens) * scale)
    max_token = int(rounded.max())
    min_token = int(rounded.min())
    assert max_token - min_token <= vocab_size, (min_token, max_token, vocab_size)

    def token_iter():
        for tokens in dct_tokens:
            ints = (np.around(tokens * scale) - min_token).astype(int)
            yield "".join(map(chr, ints))

    bpe = ByteLevelBPETokenizer()
    alphabet = [chr(i) for i in range(max_token - min_token + 1)]
    trainer = BpeTrainer(
        vocab_size=vocab_size,
        min_frequency=min_frequency,
        show_progress=False,
        special_tokens=[],
        initial_alphabet=alphabet,
        max_token_length=10000,
    )
    # As the reference: the inner tokenizer, so the custom alphabet is used.
    bpe._tokenizer.train_from_iterator(token_iter(), trainer=trainer)
    return bpe, min_token, max_token


def coefficients(chunk, scale):
    return np.around(dct(chunk, axis=0, norm="ortho") * scale).flatten()


def encode(bpe, min_token, scale, chunk):
    coeff = coefficients(chunk, scale)
    text = "".join(map(chr, np.maximum(coeff - min_token, 0).astype(int)))
    return bpe.encode(text).ids


def decode(bpe, min_token, scale, ids, horizon, dims):
    try:
        text = bpe.decode(ids)
        coeff = np.array(list(map(ord, text))) + min_token
        coeff = coeff.reshape(-1, dims)
        assert coeff.shape == (horizon, dims), coeff.shape
        failed = False
    except Exception:
        coeff = np.zeros((horizon, dims))
        failed = True
    return idct(coeff / scale, axis=0, norm="ortho"), failed


def main():
    work = Path(sys.argv[1])
    train = np.load(work / "train.npy").astype(np.float64)
    test = np.load(work / "test.npy").astype(np.float64)
    request = json.loads((work / "request.json").read_text())
    _, horizon, dims = test.shape
    out = {}
    for cfg in request["configs"]:
        name = cfg["name"]
        t0 = time.perf_counter()
        bpe, min_token, max_token = fit(
            list(train), cfg["scale"], cfg["vocab_size"], cfg["min_frequency"]
        )
        fit_s = time.perf_counter() - t0
        coeffs = [coefficients(c, cfg["scale"]).astype(np.int64).tolist() for c in test]
        ids = [encode(bpe, min_token, cfg["scale"], c) for c in test]
        decoded, failed = zip(
            *(decode(bpe, min_token, cfg["scale"], i, horizon, dims) for i in ids)
        )
        np.save(work / f"decoded_{name}.npy", np.stack(decoded).astype("<f8"))
        corrupt, corrupt_failed = zip(
            *(
                decode(bpe, min_token, cfg["scale"], i, horizon, dims)
                for i in request["corrupt"][name]
            )
        )
        np.save(work / f"corrupt_{name}.npy", np.stack(corrupt).astype("<f8"))
        out[name] = {
            "min_token": min_token,
            "max_token": max_token,
            "vocab_size": bpe.get_vocab_size(),
            "model": json.loads(bpe._tokenizer.to_str())["model"],
            "coefficients": coeffs,
            "ids": ids,
            "decode_failed": list(failed),
            "corrupt_failed": list(corrupt_failed),
            "fit_s": fit_s,
        }
    (work / "reference.json").write_text(json.dumps(out))


if __name__ == "__main__":
    main()
