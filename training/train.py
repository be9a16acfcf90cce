"""`python -m training.train --config edge --data DIR`: trains IST-Net on
samples written by `istnet dataset` (docs/TRAINING.md).

The recipe is the public code's, scaled to the budget: Adam (betas 0.5,
0.999) under a triangular cyclic learning rate from 1e-5 to 1e-3 with
three cycles over the run (the published run: step_size_up = total / 6),
batch-norm momentum 0.9 · 0.5^(progress · 30) clipped at 0.01 (the
published: halved every 4000 of 120000 iterations). bfloat16 autocast on
CPUs that have it (`--precision`), checkpoints every `--checkpoint-every`
iterations into `--out`, resumable bit for bit on the CPU (`--resume`),
and `torchrun --nproc_per_node K` for several processes (gloo on CPUs,
nccl on GPUs), each taking its share of every batch.
"""

import argparse
import hashlib
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import distributed as dist

from .config import CONFIGS
from .data import load, to_batch
from .losses import ALL_TERMS, forward_train, loss
from .model import ISTNet


def set_bn_momentum(model, momentum):
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.momentum = momentum


def bn_momentum(progress):
    return max(0.9 * 0.5 ** (progress * 30), 0.01)


def published_state_dict(path):
    """The model's weights from a checkpoint as the official repository's
    training saves it (gorilla's save_checkpoint: a dict with `model`,
    `optimizer` and `meta`; DataParallel's `module.` prefix removed) or
    as this trainer saves it."""
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    state = ckpt.get("model", ckpt.get("state_dict", ckpt)) if isinstance(ckpt, dict) else ckpt
    return {k.removeprefix("module."): v for k, v in state.items()}


def file_hash(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


class TrainGraph(torch.nn.Module):
    """The training forward pass as one module, for DistributedDataParallel."""

    def __init__(self, model, terms):
        super().__init__()
        self.model, self.terms = model, terms

    def forward(self, batch):
        return forward_train(self.model, batch, self.terms)


class Trainer:
    def __init__(self, args):
        self.args = args
        self.cfg = CONFIGS[args.config]
        self.rank = int(os.environ.get("RANK", 0))
        self.world = int(os.environ.get("WORLD_SIZE", 1))
        self.device = torch.device(args.device)
        if self.world > 1:
            dist.init_process_group("nccl" if self.device.type == "cuda" else "gloo")
            if self.device.type == "cuda":
                self.device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
                torch.cuda.set_device(self.device)
        torch.manual_seed(args.seed)
        self.manifest, self.arrays = load(args.data, args.max_samples)
        if self.manifest["config"] != self.cfg.name:
            sys.exit(f"{args.data}: samples of config {self.manifest['config']}, "
                     f"not {self.cfg.name}")
        self.samples = len(self.arrays["category"])
        self.terms = tuple(args.terms.split(","))
        model = ISTNet(self.cfg)
        if args.init_from:
            missing, unexpected = model.load_state_dict(published_state_dict(args.init_from),
                                                        strict=False)
            if unexpected:
                sys.exit(f"{args.init_from}: parameters this config lacks: {unexpected[:5]}")
            self.log(f"initialised from {args.init_from} ({len(missing)} missing)")
        # ResNet's classifier is in the published state_dict but no path
        # uses it: frozen, so neither the optimiser nor DDP waits for it.
        model.rgb_cam_extractor.model.feats.fc.requires_grad_(False)
        self.model = model.to(self.device).train()
        graph = TrainGraph(self.model, self.terms)
        self.net = (torch.nn.parallel.DistributedDataParallel(
            graph, find_unused_parameters=set(self.terms) != set(ALL_TERMS))
            if self.world > 1 else graph)
        trained = [p for p in self.model.parameters() if p.requires_grad]
        self.opt = torch.optim.Adam(trained, lr=1e-3, betas=(0.5, 0.999))
        step_up = max(1, args.iterations // 6)
        self.sched = torch.optim.lr_scheduler.CyclicLR(
            self.opt, base_lr=1e-5, max_lr=1e-3, step_size_up=step_up, mode="triangular",
            cycle_momentum=False)
        self.iteration = 0
        self.order = np.random.default_rng(args.seed)
        self.pending = np.empty(0, dtype=np.int64)
        self.jitter = torch.Generator().manual_seed(args.seed + 1)
        self.history = []
        if args.resume:
            self.restore(args.resume)

    def log(self, text):
        if self.rank == 0:
            print(text, file=sys.stderr, flush=True)

    def restore(self, path):
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
        self.model.load_state_dict(ckpt["model"])
        self.opt.load_state_dict(ckpt["optimizer"])
        self.sched.load_state_dict(ckpt["scheduler"])
        self.iteration = ckpt["iteration"]
        self.order.bit_generator.state = ckpt["order_state"]
        self.pending = ckpt["pending"]
        self.jitter.set_state(ckpt["jitter_state"])
        torch.set_rng_state(ckpt["torch_state"])
        self.history = ckpt.get("history", [])
        self.log(f"resumed {path} at iteration {self.iteration}")

    def save(self, path):
        if self.rank != 0:
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        ckpt = {"model": self.model.state_dict(), "optimizer": self.opt.state_dict(),
                "scheduler": self.sched.state_dict(), "iteration": self.iteration,
                "order_state": self.order.bit_generator.state, "pending": self.pending,
                "jitter_state": self.jitter.get_state(), "torch_state": torch.get_rng_state(),
                "history": self.history,
                "meta": {"config": self.cfg.name, "data": str(self.args.data),
                         "data_manifest": file_hash(Path(self.args.data) / "manifest.json"),
                         "samples": self.samples, "terms": self.terms,
                         "batch": self.args.batch}}
        tmp = path.with_suffix(".tmp")
        torch.save(ckpt, tmp)
        tmp.replace(path)

    def next_rows(self):
        """Row indices of the next batch: a permutation per pass over the
        data, cut into batches; each rank takes its share."""
        while len(self.pending) < self.args.batch:
            self.pending = np.concatenate([self.pending, self.order.permutation(self.samples)])
        batch, self.pending = self.pending[:self.args.batch], self.pending[self.args.batch:]
        return np.sort(batch[self.rank::self.world])

    def step(self, rows):
        batch = {k: v.to(self.device) for k, v in
                 to_batch(self.manifest, self.arrays, rows, self.jitter).items()}
        set_bn_momentum(self.model, bn_momentum(self.iteration / self.args.iterations))
        bf16 = self.args.precision == "bf16"
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=bf16):
            out = self.net(batch)
        total, parts = loss(out, batch, self.terms)
        self.opt.zero_grad(set_to_none=True)
        total.backward()
        self.opt.step()
        self.sched.step()
        return float(total.detach()), parts

    def check_ranks_agree(self):
        """Every rank holds the same weights (DistributedDataParallel's
        promise, checked): the parameters' checksum gathered from all."""
        total = torch.stack([p.detach().double().sum() for p in self.model.parameters()]).sum()
        sums = [torch.zeros((), dtype=torch.float64) for _ in range(self.world)]
        dist.all_gather(sums, total.cpu())
        if any(float(x) != float(sums[0]) for x in sums):
            raise RuntimeError(f"ranks disagree: parameter checksums {sums}")
        self.log(f"weights identical on {self.world} ranks")

    def run(self):
        args = self.args
        start, seen, t0 = self.iteration, 0, time.perf_counter()
        avg = None
        end = args.iterations if args.stop_after is None else min(args.iterations,
                                                                   start + args.stop_after)
        while self.iteration < end:
            total, parts = self.step(self.next_rows())
            self.iteration += 1
            seen += args.batch
            avg = total if avg is None else 0.98 * avg + 0.02 * total
            if self.iteration % args.log_every == 0 or self.iteration == args.iterations:
                rate = seen / (time.perf_counter() - t0)
                self.history.append({"iteration": self.iteration, "loss": avg, **parts,
                                     "lr": self.sched.get_last_lr()[0], "samples_per_s": rate})
                done = self.iteration / args.iterations
                bar = "=" * int(30 * done)
                self.log(f"\r[{bar:<30}] {self.iteration}/{args.iterations} loss {avg:.4f} "
                         + " ".join(f"{k} {v:.3f}" for k, v in parts.items())
                         + f" {rate:.1f} samples/s")
            if self.iteration % args.checkpoint_every == 0 or self.iteration == end:
                self.save(Path(args.out) / "last.pt")
        if self.world > 1:
            self.check_ranks_agree()
        if self.rank == 0:
            (Path(args.out) / "history.json").write_text(json.dumps(self.history, indent=1) + "\n")
        return start


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", choices=sorted(CONFIGS), default="edge")
    p.add_argument("--data", required=True, help="a directory written by `istnet dataset`")
    p.add_argument("--out", default="target/train", help="checkpoints and history")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--iterations", type=int, default=10000)
    p.add_argument("--batch", type=int, default=24)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--precision", choices=("fp32", "bf16"), default="bf16")
    p.add_argument("--terms", default=",".join(ALL_TERMS),
                   help="loss terms: main,qo,cam,world (the ablation's E1-E5)")
    p.add_argument("--resume", help="a checkpoint of this trainer to continue")
    p.add_argument("--init-from", help="weights to start from (an official IST-Net checkpoint)")
    p.add_argument("--checkpoint-every", type=int, default=200)
    p.add_argument("--log-every", type=int, default=10)
    p.add_argument("--stop-after", type=int,
                   help="stop after this many iterations (the schedule still spans --iterations); "
                        "continue with --resume")
    p.add_argument("--max-samples", type=int)
    p.add_argument("--threads", type=int, help="torch threads (default: torch's)")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    Trainer(args).run()


if __name__ == "__main__":
    main()
