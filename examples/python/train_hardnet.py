"""Trains a small L2Net-style descriptor with the HardNet loss on a PorePatch version, on CPU,
and prints FPR95 on the version's verification pairs before and after (JSON on the last line).

    python examples/python/train_hardnet.py demo-store demo --steps 300

Batches come from `porepatch.torch.PointBatchSampler` (HyNet mode: each patch at most once per
epoch; under DDP each rank gets its own points) and one `gather_f32` each; the evaluation is
`porepatch.eval.evaluate`, equal to `porepatch eval` for the same descriptor.
"""

import argparse
import json

import torch
import torch.nn as nn
import torch.nn.functional as F

import porepatch
import porepatch.torch as ppt
from porepatch.eval import evaluate


def l2net(dim: int = 128) -> nn.Module:
    """A reduced L2Net/HardNet: strided convolutions to 8×8, then a linear projection."""
    def block(i, o, stride):
        return [nn.Conv2d(i, o, 3, stride, 1, bias=False), nn.BatchNorm2d(o, affine=False), nn.ReLU()]

    return nn.Sequential(
        *block(1, 32, 1), *block(32, 64, 2), *block(64, 64, 2), nn.Flatten(), nn.Linear(64 * 8 * 8, dim)
    )


def hardnet_loss(a: torch.Tensor, p: torch.Tensor, margin: float = 1.0) -> torch.Tensor:
    """HardNet's triplet margin loss with the hardest in-batch negative of each pair."""
    dist = torch.cdist(a, p)
    pos = dist.diagonal()
    masked = dist + 10.0 * torch.eye(len(a))
    neg = torch.minimum(masked.min(dim=0).values, masked.min(dim=1).values)
    return F.relu(margin + pos - neg).mean()


def describe(net: nn.Module):
    def run(x):
        net.eval()
        with torch.no_grad():
            return F.normalize(net(torch.from_numpy(x))).numpy()

    return run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("store")
    ap.add_argument("ref")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--batch-size", type=int, default=128)
    ap.add_argument("--lr", type=float, default=0.01)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.manual_seed(args.seed)
    torch.set_num_threads(2)
    ds = porepatch.open(args.store, ref=args.ref)
    net = l2net()
    before = evaluate(ds, describe(net))["fpr95"]
    opt = torch.optim.SGD(net.parameters(), lr=args.lr, momentum=0.9, weight_decay=1e-4)
    sampler = ppt.PointBatchSampler(ds, batch_size=args.batch_size, seed=args.seed)
    b, step, epoch = args.batch_size, 0, 0
    while step < args.steps:
        sampler.set_epoch(epoch)
        for batch in sampler.batches():
            if step == args.steps:
                break
            net.train()
            d = F.normalize(net(torch.from_numpy(ds.gather_f32(batch))))
            loss = hardnet_loss(d[:b], d[b:])
            opt.zero_grad()
            loss.backward()
            opt.step()
            step += 1
            if step % 50 == 0:
                print(f"step {step}: loss {loss.item():.4f}", flush=True)
        epoch += 1
    after = evaluate(ds, describe(net))
    print(json.dumps({"steps": step, "epochs": epoch, "fpr95_before": before, "fpr95_after": after["fpr95"],
                      "auc_after": after["auc"]}))


if __name__ == "__main__":
    main()
