#!/usr/bin/env python3
"""Generate the PyTorch reference fixtures of chorus-nn.

Run once (torch from PyPI is a large download) and commit the JSON files, so that the Rust tests
and CI need no Python:

    python3 -m venv /work/venvs/torch && /work/venvs/torch/bin/pip install torch numpy
    /work/venvs/torch/bin/python tools/torch/make_fixtures.py [OUT_DIR]

OUT_DIR defaults to crates/chorus-nn/tests/fixtures next to this repository's root. Every file is
deterministic: fixed seeds, float64 for the layer/loss fixtures (so the Rust f32 tests compare
against an exact reference), and for the optimiser and clipping fixtures both a float64 run and a
torch float32 run (our f32 optimisers must reproduce torch's f32 arithmetic closely).

File format (all files):
    {"torch_version": "...", "meta": {...}, "tensors": {"name": {"shape": [...], "data": [...]}}}
Optimiser files add "cases": [{"dtype", "hyper", "p0", "grads": [[..]xK], "params": [[..]xK]}],
where params[k] is the parameter vector after step k+1 with grads[k]; a hyper-parameter set with
"lr_scale_per_step" ran step k at lr * lr_scale_per_step[k] (the warm-up multiplier). clip_grad_norm.json adds
"cases": [{"dtype", "max_norm", "grads": [[..]..], "shapes", "total_norm", "clipped": [[..]..]}].
"""

import json
import os
import sys

import torch
import torch.nn.functional as F

K_STEPS = 10
# Learning-rate multipliers per step for the warm-up cases (PPO's x0.01, then the full rate).
WARMUP = [0.01, 0.01, 0.01, 1.0, 1.0, 1.0, 0.5, 1.0, 1.0, 1.0]
N_PARAMS = 40  # > 32: exercises both torch's AVX-512 vector loop and its scalar tail


def tensor_entry(t):
    t = t.detach()
    return {"shape": list(t.shape), "data": t.reshape(-1).tolist()}


def write(out_dir, name, meta, tensors=None, cases=None):
    doc = {"torch_version": torch.__version__, "meta": meta}
    if tensors is not None:
        doc["tensors"] = {k: tensor_entry(v) for k, v in tensors.items()}
    if cases is not None:
        doc["cases"] = cases
    path = os.path.join(out_dir, name)
    with open(path, "w") as f:
        json.dump(doc, f, separators=(",", ":"))
        f.write("\n")
    print(f"wrote {path} ({os.path.getsize(path)} bytes)")


def gru_fixture(out_dir):
    torch.manual_seed(1)
    i_sz, h_sz, t_len, batch = 5, 7, 12, 3
    gru = torch.nn.GRU(i_sz, h_sz, num_layers=1, batch_first=False).double()
    x = torch.randn(t_len, batch, i_sz, dtype=torch.float64, requires_grad=True)
    h0 = torch.randn(batch, h_sz, dtype=torch.float64, requires_grad=True)
    out, h_n = gru(x, h0.unsqueeze(0))
    grad_out = torch.randn(t_len, batch, h_sz, dtype=torch.float64)
    loss = (out * grad_out).sum()
    loss.backward()
    assert torch.allclose(h_n[0], out[-1])
    write(
        out_dir,
        "gru.json",
        {
            "input_size": i_sz,
            "hidden_size": h_sz,
            "seq_len": t_len,
            "batch": batch,
            "gate_order": "r,z,n (torch.nn.GRU)",
            "loss": "sum(out * grad_out)",
            "init": "torch default U(+-1/sqrt(hidden)), torch.manual_seed(1)",
        },
        {
            "x": x,
            "h0": h0,
            "weight_ih": gru.weight_ih_l0,
            "weight_hh": gru.weight_hh_l0,
            "bias_ih": gru.bias_ih_l0,
            "bias_hh": gru.bias_hh_l0,
            "out": out,
            "grad_out": grad_out,
            "grad_x": x.grad,
            "grad_h0": h0.grad,
            "grad_weight_ih": gru.weight_ih_l0.grad,
            "grad_weight_hh": gru.weight_hh_l0.grad,
            "grad_bias_ih": gru.bias_ih_l0.grad,
            "grad_bias_hh": gru.bias_hh_l0.grad,
        },
    )


def layer_norm_fixture(out_dir):
    torch.manual_seed(2)
    b, d, eps = 4, 6, 1e-5
    x = (torch.randn(b, d, dtype=torch.float64) * 2.0 + 0.5).requires_grad_(True)
    weight = (1.0 + 0.3 * torch.randn(d, dtype=torch.float64)).requires_grad_(True)
    bias = (0.2 * torch.randn(d, dtype=torch.float64)).requires_grad_(True)
    out = F.layer_norm(x, (d,), weight, bias, eps)
    grad_out = torch.randn(b, d, dtype=torch.float64)
    (out * grad_out).sum().backward()
    write(
        out_dir,
        "layer_norm.json",
        {"batch": b, "dim": d, "eps": eps, "loss": "sum(out * grad_out)"},
        {
            "x": x,
            "weight": weight,
            "bias": bias,
            "out": out,
            "grad_out": grad_out,
            "grad_x": x.grad,
            "grad_weight": weight.grad,
            "grad_bias": bias.grad,
        },
    )


def nll_fixture(out_dir):
    torch.manual_seed(3)
    n, c = 8, 6
    logits = (torch.randn(n, c, dtype=torch.float64) * 1.5).requires_grad_(True)
    targets = torch.randint(1, c, (n,))
    targets[[0, 3, 6]] = 0  # ignored rows
    loss = F.nll_loss(F.log_softmax(logits, dim=1), targets, ignore_index=0, reduction="mean")
    loss.backward()
    write(
        out_dir,
        "nll_ignore.json",
        {
            "n": n,
            "classes": c,
            "ignore_index": 0,
            "reduction": "mean over non-ignored rows",
            "loss": loss.item(),
        },
        {
            "logits": logits,
            "targets": targets.to(torch.float64),
            "loss": loss.reshape(1),
            "grad_logits": logits.grad,
        },
    )


def clip_fixture(out_dir):
    torch.manual_seed(4)
    n, d, temp = 5, 4, 1.0
    a = torch.randn(n, d, dtype=torch.float64, requires_grad=True)
    b = torch.randn(n, d, dtype=torch.float64, requires_grad=True)
    sim = F.cosine_similarity(a.unsqueeze(1), b.unsqueeze(0), dim=-1) * temp
    labels = torch.arange(n)
    loss = (F.cross_entropy(sim, labels) + F.cross_entropy(sim.t(), labels)) / 2
    loss.backward()
    write(
        out_dir,
        "clip_loss.json",
        {
            "n": n,
            "dim": d,
            "temperature": temp,
            "sim": "sim[i][j] = cos(a_i, b_j) * temperature (F.cosine_similarity, eps 1e-8)",
            "loss": loss.item(),
        },
        {
            "a": a,
            "b": b,
            "sim": sim,
            "loss": loss.reshape(1),
            "grad_a": a.grad,
            "grad_b": b.grad,
        },
    )


def make_grads(gen, dtype):
    """K gradient vectors with magnitudes spread over four decades (exercises eps and scale)."""
    scale = 10.0 ** torch.empty(N_PARAMS, dtype=torch.float64).uniform_(-3.0, 1.0, generator=gen)
    grads = []
    for k in range(K_STEPS):
        g = torch.randn(N_PARAMS, dtype=torch.float64, generator=gen) * scale
        if k == 4:
            g[3] = 0.0  # a zero gradient in the middle of the run
        grads.append(g.to(dtype))
    return grads


def run_optimiser(make_opt, hyper, seed, dtype):
    gen = torch.Generator().manual_seed(seed)
    p0 = torch.randn(N_PARAMS, dtype=torch.float64, generator=gen).to(dtype)
    grads = make_grads(gen, dtype)
    p = torch.nn.Parameter(p0.clone())
    opt = make_opt([p], hyper)
    params = []
    scales = hyper.get("lr_scale_per_step")
    for k, g in enumerate(grads):
        if scales is not None:
            # Warm-up as the seed code does it: param_group["lr"] = lr * multiplier.
            opt.param_groups[0]["lr"] = hyper["lr"] * scales[k]
        opt.zero_grad()
        p.grad = g.clone()
        opt.step()
        params.append(p.detach().clone().tolist())
    return {
        "dtype": "float64" if dtype == torch.float64 else "float32",
        "seed": seed,
        "hyper": hyper,
        "p0": p0.tolist(),
        "grads": [g.tolist() for g in grads],
        "params": params,
    }


def optimiser_fixture(out_dir, name, make_opt, hypers, meta):
    cases = []
    for i, hyper in enumerate(hypers):
        for dtype in (torch.float64, torch.float32):
            cases.append(run_optimiser(make_opt, hyper, 100 + i, dtype))
    meta = dict(meta, steps=K_STEPS, n_params=N_PARAMS, foreach=False)
    write(out_dir, name, meta, cases=cases)


def adam(ps, h):
    return torch.optim.Adam(
        ps, lr=h["lr"], betas=(h["beta1"], h["beta2"]), eps=h["eps"],
        weight_decay=h["weight_decay"], foreach=False,
    )


def rmsprop(ps, h):
    return torch.optim.RMSprop(
        ps, lr=h["lr"], alpha=h["alpha"], eps=h["eps"], weight_decay=h["weight_decay"],
        momentum=0.0, centered=False, foreach=False,
    )


def sgd(ps, h):
    return torch.optim.SGD(
        ps, lr=h["lr"], momentum=h["momentum"], dampening=0.0,
        weight_decay=h["weight_decay"], nesterov=False, foreach=False,
    )


def clip_grad_norm_fixture(out_dir):
    shapes = [[3, 4], [5], [2, 2, 2]]
    cases = []
    gen = torch.Generator().manual_seed(5)
    base = [torch.randn(*s, dtype=torch.float64, generator=gen) for s in shapes]
    total64 = torch.sqrt(sum((g * g).sum() for g in base)).item()
    # max_norm below the norm (clips), far above (no-op), and 10 (the QMIX/PPO value).
    for max_norm in (0.5, 1000.0, 10.0, total64 * 0.9):
        for dtype in (torch.float64, torch.float32):
            ps = [torch.nn.Parameter(torch.zeros(*s, dtype=dtype)) for s in shapes]
            for p, g in zip(ps, base):
                p.grad = g.to(dtype).clone()
            grads = [p.grad.reshape(-1).tolist() for p in ps]
            total = torch.nn.utils.clip_grad_norm_(ps, max_norm, foreach=False)
            cases.append({
                "dtype": "float64" if dtype == torch.float64 else "float32",
                "max_norm": max_norm,
                "shapes": shapes,
                "grads": grads,
                "total_norm": total.item(),
                "clipped": [p.grad.reshape(-1).tolist() for p in ps],
            })
    write(
        out_dir,
        "clip_grad_norm.json",
        {"norm_type": 2, "rule": "coef = max_norm/(total+1e-6), grads *= min(coef, 1)"},
        cases=cases,
    )


def main():
    here = os.path.dirname(os.path.abspath(__file__))
    default = os.path.join(here, "..", "..", "crates", "chorus-nn", "tests", "fixtures")
    out_dir = os.path.abspath(sys.argv[1] if len(sys.argv) > 1 else default)
    os.makedirs(out_dir, exist_ok=True)
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(1)
    # Consumers of the layer/loss fixtures first.
    gru_fixture(out_dir)
    layer_norm_fixture(out_dir)
    nll_fixture(out_dir)
    clip_fixture(out_dir)
    optimiser_fixture(
        out_dir, "adam.json", adam,
        [
            {"lr": 1e-3, "beta1": 0.9, "beta2": 0.999, "eps": 1e-8, "weight_decay": 0.0},
            {"lr": 7e-4, "beta1": 0.9, "beta2": 0.999, "eps": 1e-5, "weight_decay": 0.0},
            {"lr": 1e-3, "beta1": 0.9, "beta2": 0.999, "eps": 1e-8, "weight_decay": 0.01},
            {"lr": 7e-4, "beta1": 0.9, "beta2": 0.999, "eps": 1e-5, "weight_decay": 0.0,
             "lr_scale_per_step": WARMUP},
        ],
        {"optimizer": "torch.optim.Adam", "amsgrad": False},
    )
    optimiser_fixture(
        out_dir, "rmsprop.json", rmsprop,
        [
            {"lr": 7e-4, "alpha": 0.99, "eps": 1e-8, "weight_decay": 0.0},
            {"lr": 1e-2, "alpha": 0.99, "eps": 1e-5, "weight_decay": 0.01},
            {"lr": 7e-4, "alpha": 0.99, "eps": 1e-8, "weight_decay": 0.0,
             "lr_scale_per_step": WARMUP},
        ],
        {"optimizer": "torch.optim.RMSprop", "momentum": 0.0, "centered": False},
    )
    optimiser_fixture(
        out_dir, "sgd.json", sgd,
        [
            {"lr": 0.1, "momentum": 0.0, "weight_decay": 0.0},
            {"lr": 0.05, "momentum": 0.9, "weight_decay": 0.0},
            {"lr": 0.05, "momentum": 0.9, "weight_decay": 0.01},
        ],
        {"optimizer": "torch.optim.SGD", "dampening": 0.0, "nesterov": False},
    )
    clip_grad_norm_fixture(out_dir)


if __name__ == "__main__":
    main()
