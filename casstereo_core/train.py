"""`casstereo train`: multi-stage training on procedural scenes, resumable, time-boxed.

Sample i of the run is rendered from seed ``base_seed + i``, so a resumed run sees exactly
the samples an uninterrupted one would have seen. Validation and the run's
model.safetensors use an exponential moving average of the weights (``--ema``).
"""
from __future__ import annotations

import argparse
import copy
import csv
import json
import math
import os
import platform
import signal
import sys
import time
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Sampler

from .allocator import keep_freed_memory
from .cascade import CascadeStereo, build_model
from .ema import WeightEMA
from .imageio import write_png
from .loss import cascade_loss, valid_mask
from .plots import line_chart
from .presets import Preset, load_preset, preset_from_json
from .progress import progress
from .regularization import CostRegularization
from .stop_signals import stop_requests
from .weights import load_into, read_weights, save_weights

CHECKPOINT = "checkpoint.pt"
CSV_FIELDS = ["step", "samples", "minutes", "lr", "loss", "epe", "bad2", "val_epe", "val_bad2"]
STOP_BUDGET, STOP_SIGNAL = 1, 2  # why a run ends before --steps (a signal outranks the --minutes budget)


class CheckpointError(ValueError):
    """A checkpoint that is missing, unreadable or does not match the run."""


@dataclass
class Recipe:
    """What defines a run; stored in the checkpoint and checked on resume."""

    preset: str
    batch: int
    height: int
    width: int
    lr: float
    weight_decay: float
    total_steps: int
    warmup_steps: int
    clip: float
    base_seed: int
    augment: bool
    scenes: str
    distribution_weight: float = 0.0
    single_modal: bool = False
    train_only: str = ""
    low_noise: float = 0.0
    new_lr: float | None = None
    jpeg: float = 0.0

    def schedule(self, step: int) -> float:
        """LR factor: linear warm-up, then cosine decay to 5 % at total_steps."""
        if step < self.warmup_steps:
            return (step + 1) / self.warmup_steps
        t = min(1.0, (step - self.warmup_steps) / max(1, self.total_steps - self.warmup_steps))
        return 0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * t))


class SeedRange(Sampler[int]):
    """Sample indices start, start+1, ... (each rank takes its share of every step)."""

    def __init__(self, start: int, count: int, batch: int, rank: int, world: int) -> None:
        self.start, self.count, self.batch, self.rank, self.world = start, count, batch, rank, world

    def __iter__(self):
        step_size = self.batch * self.world
        for step in range(self.count):
            base = self.start + step * step_size + self.rank * self.batch
            yield from range(base, base + self.batch)

    def __len__(self) -> int:
        return self.count * self.batch


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="light_cas")
    parser.add_argument("--out", default=None, help="run folder (default runs/PRESET)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out exactly")
    parser.add_argument("--init", type=Path, default=None,
                        help="start a new run from these weights (another recipe, e.g. a GPU run's)")
    parser.add_argument("--minutes", type=float, default=None, help="stop after this wall-clock budget")
    parser.add_argument("--steps", type=int, default=200_000, help="length of the LR schedule")
    parser.add_argument("--stop-after", type=int, default=None, help="stop after this many steps in this run")
    parser.add_argument("--batch", type=int, default=4, help="per process")
    parser.add_argument("--crop", default="256x512", help="HxW of the training pairs")
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--new-lr", type=float, default=None,
                        help="learning rate of the modules --init adds to its weights (a refinement, volume "
                             "filters, candidate scoring, stacked hourglasses; default: --lr)")
    parser.add_argument("--weight-decay", type=float, default=1e-4)
    parser.add_argument("--warmup", type=int, default=500)
    parser.add_argument("--clip", type=float, default=1.0)
    parser.add_argument("--ema", type=float, default=0.999,
                        help="decay of the weight average that is validated and shipped (0: the raw weights)")
    parser.add_argument("--seed", type=int, default=0, help="first sample's seed")
    parser.add_argument("--augment", action=argparse.BooleanOptionalAction, default=True,
                        help="camera effects and training augmentations (--no-augment: clean views, "
                             "a first curriculum phase)")
    parser.add_argument("--scenes", default="full",
                        choices=["simple", "full", "lattices", "clutter", "detailed", "mixed", "foliage"],
                        help="scene generator level (simple: a first curriculum phase; lattices: "
                             "full with a fifth of the non-bar objects see-through lattices; clutter: "
                             "more and smaller objects, a tenth of them lattices; detailed: full with "
                             "photo and noise textures never magnified past a pixel; mixed: full and "
                             "detailed scenes in turn; foliage: detailed with a tenth of the non-bar "
                             "objects plants of many narrow leaves at their own depths)")
    parser.add_argument("--low-noise", type=float, default=0.0,
                        help="share of training pairs with a quarter of the sensor noise (a well-lit, "
                             "low-gain camera, like the DSLR-made Middlebury scenes; 0: all at the "
                             "robot-camera range)")
    parser.add_argument("--jpeg", type=float, default=0.0,
                        help="share of training pairs whose views are both JPEG-compressed (quality "
                             "30-95), as image_transport's compressed streams and compressed bags deliver them")
    parser.add_argument("--distribution-loss", type=float, default=0.0,
                        help="weight of each stage's cross-entropy against the ground truth's "
                             "disparity histogram over its hypotheses (0: smooth-L1 only)")
    parser.add_argument("--single-modal", action="store_true",
                        help="train with the preset's single-modal regression, as inference runs "
                             "(default: training regresses over all planes)")
    parser.add_argument("--train-only", default="",
                        help="train only these modules of the network (comma-separated), the rest frozen "
                             "as --init gives it: refinement, volume_filter (every stage's), "
                             "candidate_scoring or a module's qualified name such as stages.2 (the third "
                             "stage) or features.levels.2 (its features)")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--precision", default="fp32", choices=["fp32", "bf16"],
                        help="bf16: the network's forward pass under bf16 autocast, weights, loss and "
                             "optimiser in fp32 (CPUs with AMX or AVX-512 BF16, CUDA from Ampere)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--workers", type=int, default=None,
                        help="data loader processes (default: 1, or 0 when training on a CPU whose "
                             "cores the torch threads already take: rendering in the training process "
                             "between steps was faster there than a process competing for the cores)")
    parser.add_argument("--checkpoint-minutes", type=float, default=5.0)
    parser.add_argument("--val-pairs", type=int, default=8,
                        help="tuning pairs (never the held-out test pairs) scored at each checkpoint")
    parser.add_argument("--keep-snapshots", action="store_true",
                        help="also keep each checkpoint's shipped weights as snapshots/step_NNNNNN.safetensors "
                             "(to choose among with scripts/ship_weights.py)")


def channels_last_2d(model: CascadeStereo) -> CascadeStereo:
    """2D convolution weights in channels-last layout (a training step ~8 % faster on the
    CPU with channels-last inputs; the 3D regularisation makes its volumes channels-last
    itself, ``regularization.channels_last_3d``). Values are unchanged."""
    for module in model.modules():
        if isinstance(module, torch.nn.Conv2d):
            module.to(memory_format=torch.channels_last)
    return model


def trained_modules(model: CascadeStereo, train_only: str) -> list[str]:
    """Qualified names of the modules ``--train-only`` trains, for each comma-separated
    entry: the one of that qualified name (e.g. "stages.2") or all called so (the refinement,
    every stage's volume filter); none without it."""
    names: list[str] = []
    for entry in filter(None, train_only.split(",")):
        found = [name for name, _ in model.named_modules()
                 if name == entry or (not entry.isdigit() and name.rsplit(".", 1)[-1] == entry)]
        if not found:
            raise ValueError(f"--train-only {entry}: preset {model.preset.name} has no {entry}")
        names += found
    return names


def _inside(name: str, modules: list[str]) -> bool:
    return any(name == m or name.startswith(m + ".") for m in modules)


def trainable(model: CascadeStereo, train_only: str) -> list[torch.nn.Parameter]:
    """The parameters to optimise: all, or only those of the modules ``train_only`` names;
    the others stop taking gradients."""
    if not train_only:
        return list(model.parameters())
    modules = trained_modules(model, train_only)
    for name, parameter in model.named_parameters():
        parameter.requires_grad_(_inside(name, modules))
    return [p for p in model.parameters() if p.requires_grad]


def parameter_groups(model: CascadeStereo, train_only: str, added: list[str], lr: float,
                     new_lr: float | None) -> list[dict]:
    """The optimiser's parameter groups: the trainable parameters at ``lr``, with those of
    the modules --init added (``added`` prefixes) in a group of their own at ``new_lr``."""
    params = trainable(model, train_only)
    if new_lr is None:
        return [{"params": params, "lr": lr}]
    if not added:
        raise ValueError("--new-lr sets the rate of the modules --init adds to its weights; this run adds none")
    chosen = {id(p) for p in params}
    new = [p for name, p in model.named_parameters() if id(p) in chosen and name.startswith(tuple(added))]
    if not new:
        raise ValueError(f"--new-lr: --train-only {train_only} trains none of the added modules")
    new_ids = {id(p) for p in new}
    groups = [{"params": [p for p in params if id(p) not in new_ids], "lr": lr}, {"params": new, "lr": new_lr}]
    return [g for g in groups if g["params"]]


def train_mode(model: CascadeStereo, train_only: str) -> None:
    """Training mode, except for the modules ``train_only`` freezes: their batch norms keep
    normalising with the statistics they were trained with."""
    model.train()
    modules = trained_modules(model, train_only)
    if not modules:
        return
    for name, module in model.named_modules():
        if name and not _inside(name, modules):
            module.training = False


def _crop(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"--crop must look like 256x512, got {text!r}") from None
    if h % 32 or w % 32 or h <= 0 or w <= 0:
        raise ValueError(f"--crop {text}: both sides must be positive multiples of 32")
    return h, w


def data_workers(requested: int | None, device: torch.device) -> int:
    """Data loader processes: as requested, else 1, or 0 on a CPU without a core to spare
    beyond torch's threads (a worker there slows every parallel step it interrupts)."""
    if requested is not None:
        return requested
    spare = device.type != "cpu" or (os.cpu_count() or 1) > torch.get_num_threads()
    return 1 if spare else 0


def _agreed_stop(signalled: bool, out_of_time: bool, world: int, device: torch.device) -> int:
    """0 to go on, STOP_BUDGET or STOP_SIGNAL: the strongest reason over all ranks, so that
    every rank leaves at the same step (one leaving alone hangs the others in the all-reduce)."""
    reason = STOP_SIGNAL if signalled else STOP_BUDGET if out_of_time else 0
    if world == 1:
        return reason
    shared = torch.tensor([reason], device=device)
    dist.all_reduce(shared, op=dist.ReduceOp.MAX)
    return int(shared.item())


def _single_threaded_worker(worker_id: int) -> None:
    """Data workers render on one OpenCV thread (the training process keeps the cores) and ignore
    SIGINT: a terminal's Ctrl-C reaches them too, and the training process stops them after its step."""
    import cv2
    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def data_text(scenes: str, low_noise: float, jpeg: float) -> str:
    """The training data, as the weights' provenance records it."""
    text = f"casstereo_core.data procedural scenes ({scenes})"
    text += f", {low_noise:.0%} of the pairs at low sensor noise" if low_noise else ""
    return text + (f", {jpeg:.0%} of the pairs JPEG-compressed" if jpeg else "")


def load_checkpoint(path: Path, recipe: Recipe) -> dict:
    """Read a checkpoint (tensors and plain data only) and check it belongs to this run."""
    if not path.is_file():
        raise CheckpointError(f"cannot resume: {path} does not exist")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for truncated or foreign files
        raise CheckpointError(f"cannot resume: {path} is unreadable ({type(exc).__name__}: "
                              f"{str(exc).splitlines()[0] if str(exc) else 'truncated?'})") from None
    if not isinstance(state, dict) or "recipe" not in state:
        raise CheckpointError(f"cannot resume: {path} is not a casstereo checkpoint")
    saved = state["recipe"]
    defaults = {f.name: f.default for f in fields(Recipe)}
    for key, value in vars(recipe).items():
        have = saved.get(key, defaults[key])  # a key newer than the checkpoint holds its default
        if have != value:
            raise CheckpointError(f"cannot resume: {path} has {key}={have!r}, this run asks for {value!r}")
    return state


def init_from(model: CascadeStereo, path: Path, preset: Preset) -> tuple[list[dict], list[str]]:
    """Load weights into a new run's model: weights of the same network, or of one without
    some of the run's optional parts (``Preset.additions_over``), which start untrained.
    Returns the training history they carry (earlier runs first, that file's own run last)
    and the module prefixes that start untrained."""
    tensors, saved, metadata = read_weights(path)
    fresh: list[str] = []
    if not saved.same_network(preset):
        fresh = preset.additions_over(saved) or []
        if fresh:
            parts = ", ".join("the " + prefix.rstrip(".") for prefix in fresh)
            verb = "starts" if len(fresh) == 1 else "start"
            print(f"--init {path}: preset {saved.name!r} has the run's cascade; {parts} {verb} untrained")
        elif preset.ranges_over(saved):
            print(f"--init {path}: preset {saved.name!r} is the run's network with a range of "
                  f"{saved.max_disparity:g} px, not {preset.max_disparity:g}: the same weights")
        else:
            raise CheckpointError(f"--init {path} holds preset {saved.name!r} that differs from the run's {preset.name!r}")
    load_into(model, tensors, str(path), tuple(fresh))
    for k, (stage, theirs) in enumerate(zip(model.stages, saved.stages)):
        if isinstance(stage.regularization, CostRegularization) and theirs.hourglasses < stage.spec.hourglasses:
            stage.regularization.continue_stack(theirs.hourglasses)
            print(f"stage {k + 1}: the added hourglasses start as identities, their heads as copies of the last trained one")
    run: dict = {"weights": str(path), "hardware": metadata.get("hardware", "unknown"), "train_minutes": 0.0}
    run.update({key: json.loads(metadata[key]) for key in ("recipe", "steps", "train_minutes") if key in metadata})
    return [*json.loads(metadata.get("history", "[]")), run], fresh


def save_checkpoint(path: Path, state: dict) -> None:
    """Atomic: a temp file, then rename."""
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def hardware(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"{platform.processor() or platform.machine()} CPU, {torch.get_num_threads()} threads"


def loss_text(preset: Preset, recipe: Recipe) -> str:
    """The run's loss in words, for the weights' provenance."""
    text = "smooth-L1, stage weights " + str(list(preset.loss_weights))
    if recipe.distribution_weight:
        text += f", plus {recipe.distribution_weight:g} x each stage's histogram cross-entropy"
    if recipe.single_modal:
        text += ", single-modal regression as at inference"
    if recipe.train_only:
        text += f", only the {recipe.train_only} trained (the rest frozen)"
    return text


def precision_text(precisions: list[list]) -> str:
    """The run's precisions from the steps they began, e.g. 'fp32 from step 0, bf16 from step 2400'."""
    return ", ".join(f"{name} from step {start}" for start, name in precisions)


def write_curves(log_path: Path, path: Path) -> None:
    """PNG of a run's log.csv against its step: loss; training and validation EPE; bad-2."""
    with open(log_path, newline="") as f:
        rows = list(csv.DictReader(f))

    def points(column: str) -> list[tuple[float, float]]:
        return [(float(r["step"]), float(r[column])) for r in rows if r.get(column)]

    panels = [line_chart("loss", {"training": points("loss")}, "steps", from_zero=False),
              line_chart("EPE (px)", {"training": points("epe"), "validation": points("val_epe")}, "steps",
                         from_zero=False),
              line_chart("bad-2 (%)", {"training": points("bad2"), "validation": points("val_bad2")}, "steps",
                         from_zero=False)]
    write_png(path, np.hstack(panels))


def validate(model: CascadeStereo, pairs: list, device: torch.device) -> tuple[float, float]:
    """EPE and bad-2 (%) over the pairs' valid pixels, the model in eval mode meanwhile."""
    from .estimator import StereoEstimator
    from .selection import score
    modes = {module: module.training for module in model.modules()}
    model.eval()
    result = score(StereoEstimator(model, device, trained=True), pairs)
    for module, mode in modes.items():
        module.train(mode)
    return result


def run(args: argparse.Namespace) -> int:
    from .data import SCENE_SETS, ProceduralStereoDataset
    from .selection import tuning_pairs
    from .estimator import bf16_warning, resolve_device

    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    device = resolve_device(args.device)
    if device.type == "cpu":
        keep_freed_memory()
    if world > 1:
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
        if device.type == "cuda":
            device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
            torch.cuda.set_device(device)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.precision == "bf16" and (text := bf16_warning(device)):
        print(text, file=sys.stderr)
    workers = data_workers(args.workers, device)
    height, width = _crop(args.crop)
    for flag, share in (("--low-noise", args.low_noise), ("--jpeg", args.jpeg)):
        if not 0.0 <= share <= 1.0:
            raise ValueError(f"{flag} {share}: a share of the training pairs, between 0 and 1")
    preset: Preset = load_preset(args.preset)
    out = Path(args.out or f"runs/{preset.name}")
    recipe = Recipe(preset.name, args.batch * world, height, width, args.lr, args.weight_decay,
                    args.steps, args.warmup, args.clip, args.seed, args.augment, args.scenes,
                    args.distribution_loss, args.single_modal, args.train_only, args.low_noise, args.new_lr, args.jpeg)
    ckpt_path = out / CHECKPOINT
    if not args.resume and ckpt_path.exists():
        raise CheckpointError(f"{ckpt_path} exists: pass --resume to continue it, or choose another --out")
    if args.resume and args.init:
        raise ValueError("--init starts a new run from weights and --resume continues one: pass one of them")

    torch.manual_seed(args.seed)
    model = channels_last_2d(build_model(preset).to(device))
    step, minutes_before, history, precisions, added = 0, 0.0, [], [], []
    untrained = not args.init
    if args.init:
        history, added = init_from(model, args.init, preset)
        untrained = bool(added)
    if args.resume:
        state = load_checkpoint(ckpt_path, recipe)
        if not preset_from_json(state["preset"], str(ckpt_path)).same_network(preset):
            raise CheckpointError(f"cannot resume: {ckpt_path} was trained with a different {preset.name} preset")
        model.load_state_dict(state["model"])
        added = json.loads(state.get("added", "[]"))
    optimizer = torch.optim.AdamW(parameter_groups(model, args.train_only, added, args.lr, args.new_lr),
                                  lr=args.lr, weight_decay=args.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, recipe.schedule)
    if args.resume:
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        step, minutes_before = int(state["step"]), float(state["minutes"])
        history = json.loads(state.get("history", "[]"))
        precisions = json.loads(state.get("precisions", '[[0, "fp32"]]'))
    if not precisions or precisions[-1][1] != args.precision:
        precisions.append([step, args.precision])
    ema = WeightEMA(model, args.ema, trained=args.resume or not untrained) if args.ema else None
    if ema is not None and args.resume:
        if "ema" in state:
            ema.load_state_dict(state["ema"])
        elif rank == 0:
            print(f"{ckpt_path} holds no weight average; it starts from the resumed weights")
    net = torch.nn.parallel.DistributedDataParallel(model) if world > 1 else model
    train_mode(model, args.train_only)

    dataset = ProceduralStereoDataset(args.steps * recipe.batch, height, width, preset.max_disparity,
                                      base_seed=args.seed, config=SCENE_SETS[args.scenes], augment=args.augment,
                                      low_noise=args.low_noise, jpeg=args.jpeg)
    remaining = max(0, args.steps - step)
    loader = DataLoader(dataset, batch_size=args.batch,
                        sampler=SeedRange(step * recipe.batch, remaining, args.batch, rank, world),
                        num_workers=workers, worker_init_fn=_single_threaded_worker,
                        multiprocessing_context="spawn" if workers else None,
                        prefetch_factor=4 if workers else None)
    val_pairs = tuning_pairs(args.val_pairs) if rank == 0 else []
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / "log.csv"
    new_log = not log_path.exists()
    log_file = open(log_path, "a", newline="")
    log = csv.DictWriter(log_file, fieldnames=CSV_FIELDS)
    if new_log:
        log.writeheader()

    def checkpoint(val: bool) -> None:
        if rank:
            return
        minutes = minutes_before + (time.monotonic() - started) / 60.0
        saved = {"recipe": vars(recipe), "preset": preset.to_json(), "step": step, "minutes": minutes,
                 "history": json.dumps(history), "precisions": json.dumps(precisions), "added": json.dumps(added),
                 "model": model.state_dict(),
                 "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict()}
        if ema is not None:
            saved["ema"] = ema.state_dict()
        save_checkpoint(ckpt_path, saved)
        shipped = model
        if ema is not None:
            shipped = copy.deepcopy(model)
            shipped.load_state_dict(ema.state)
        row = {"step": step, "samples": step * recipe.batch, "minutes": f"{minutes:.2f}",
               "lr": f"{scheduler.get_last_lr()[0]:.3e}", "loss": f"{avg['loss']:.4f}",
               "epe": f"{avg['epe']:.3f}", "bad2": f"{avg['bad2']:.2f}", "val_epe": "", "val_bad2": ""}
        provenance = {"recipe": {**vars(recipe), "optimizer": "AdamW", "schedule": "warm-up + cosine",
                                 "loss": loss_text(preset, recipe),
                                 "data": data_text(args.scenes, args.low_noise, args.jpeg)},
                      "steps": step, "samples": step * recipe.batch, "train_minutes": round(minutes, 1),
                      "hardware": hardware(device), "precision": precision_text(precisions),
                      "weight_average": f"EMA, decay {ema.decay}" if ema else "none"}
        if history:
            provenance["history"] = history
            provenance["total_train_minutes"] = round(minutes + sum(h["train_minutes"] for h in history), 1)
        if val and val_pairs:
            val_epe, val_bad2 = validate(shipped, val_pairs, device)
            row.update(val_epe=f"{val_epe:.3f}", val_bad2=f"{val_bad2:.2f}")
            provenance["validation"] = {"tuning_pairs": len(val_pairs), "epe": round(val_epe, 3),
                                        "bad2": round(val_bad2, 2)}
        save_weights(out / "model.safetensors", shipped.state_dict(), preset, provenance)
        if args.keep_snapshots:
            save_weights(out / "snapshots" / f"step_{step:06d}.safetensors", shipped.state_dict(), preset,
                         provenance)
        log.writerow(row)
        log_file.flush()
        write_curves(log_path, out / "curves.png")

    started = time.monotonic()
    last_ckpt = started
    first_step = step
    avg = {"loss": 0.0, "epe": 0.0, "bad2": 0.0}
    interrupted = False
    # a signal ends the run between steps, so the checkpoint is a whole step
    with stop_requests() as stop, progress(total=args.steps, desc=f"train {preset.name}", unit="step",
                                           disable=rank != 0, initial=step) as bar:
        batches = iter(loader)
        while step < args.steps:
            out_of_time = args.minutes is not None and time.monotonic() - started > 60.0 * args.minutes
            reason = _agreed_stop(stop.is_set(), out_of_time, world, device)
            if reason:
                interrupted = reason == STOP_SIGNAL
                break
            if args.stop_after is not None and step - first_step >= args.stop_after:
                break
            batch = next(batches)
            left, right = (batch[k].to(device, memory_format=torch.channels_last) for k in ("left", "right"))
            gt = batch["disparity"].to(device).unsqueeze(1)
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=args.precision == "bf16"):
                output = net(left, right, all_heads=True, single_modal_training=recipe.single_modal)
            loss, _ = cascade_loss(output, gt, preset.loss_weights, preset.max_disparity,
                                   recipe.distribution_weight)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_([p for group in optimizer.param_groups for p in group["params"]], args.clip)
            optimizer.step()
            scheduler.step()
            if ema is not None:
                ema.update(model)
            step += 1
            with torch.no_grad():
                mask = valid_mask(gt, preset.max_disparity)
                err = (output.disparity - torch.nan_to_num(gt)).abs()[mask]
                epe, bad2 = float(err.mean()), float((err > 2).float().mean() * 100)
            fresh = step == first_step + 1
            for key, value in (("loss", loss.item()), ("epe", epe), ("bad2", bad2)):
                avg[key] = value if fresh else 0.98 * avg[key] + 0.02 * value
            bar.update(1)
            bar.set_postfix(loss=f"{avg['loss']:.3f}", epe=f"{avg['epe']:.2f}", bad2=f"{avg['bad2']:.1f}")
            if time.monotonic() - last_ckpt > 60.0 * args.checkpoint_minutes:
                checkpoint(val=True)
                last_ckpt = time.monotonic()
        checkpoint(val=not interrupted)
    log_file.close()
    if world > 1:
        dist.destroy_process_group()
    print(f"{'interrupted' if interrupted else 'stopped'} at step {step}; checkpoint {ckpt_path}, "
          f"weights {out / 'model.safetensors'}")
    return 130 if interrupted else 0
