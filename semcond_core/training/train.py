"""The training loop of the reasoning module (``semcond train CONFIG [--resume]``).

1. build or reuse the pair cache (:mod:`.pairs_data`), split it into train / val;
2. train :class:`~semcond_core.reasoning.ReasoningModule` with Adam on the deep-supervised dual-softmax
   loss (:mod:`.loss`); both images of a pair go through the module as one batch (it is single-image);
3. every ``log_every`` steps a JSON line (step, loss, per-layer losses) goes to ``OUT/log.jsonl``; every
   ``val_every`` steps a validation line (val loss per layer, precision / recall of product-similarity
   mutual nearest neighbours against the GT); every ``checkpoint_every`` steps ``OUT/checkpoint.pt``
   (a :func:`~semcond_core.checkpoint.save_checkpoint` file with the extractor/backbone identity, what
   ``--checkpoint`` takes) and ``OUT/train_state.pt`` (optimiser, step, RNG states, full weights) are
   written; the best validation score (``train.select``: MNN precision or loss; step 0 included) is kept as ``OUT/checkpoint_best.pt``;
4. at the end: ``OUT/loss_curve.png`` and ``OUT/report.json``.

``--resume`` continues from ``OUT/train_state.pt``: same weights, optimiser moments, step and batch
order (batches depend only on (seed, step)); the log is truncated to the resumed step. The training
settings may differ only in ``train.steps`` / ``*_every`` / ``threads`` (anything else is refused).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import logging
import math
import random
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..checkpoint import save_checkpoint
from ..errors import CheckpointError, InputError
from ..reasoning import ReasoningConfig, ReasoningModule
from .config import TrainConfig, load_config
from .loss import (DualSoftmaxLoss, LossConfig, calibrate_min_score, match_counts, mutual_nearest, precision_recall,
                   predicted_scores, product_similarity)
from .pairs_data import CacheInfo, PairDataset, batches, build_pair_cache, collate, pair_table, split_pairs
from .selection import Reference, kept_min_score, selection_gain
from .val_pose import auc_of, pair_pose_error

log = logging.getLogger(__name__)

STATE_FORMAT = "semcond-train-state"
STATE_VERSION = 1
# settings that may change between a run and its --resume
_RESUMABLE = ("steps", "checkpoint_every", "log_every", "val_every", "threads")


@dataclass(frozen=True)
class TrainReport:
    out_dir: str
    checkpoint: str               # last checkpoint (save_checkpoint format)
    best_checkpoint: str | None   # best validation score (train.select)
    log: str
    plot: str | None
    start_step: int
    steps: int
    train_loss: float             # mean of the last log window
    val_loss: float | None
    val_precision: float | None
    val_recall: float | None
    raw_val_precision: float | None   # raw (no reasoning) descriptors, for comparison
    raw_val_recall: float | None
    n_train_pairs: int
    n_val_pairs: int
    cache: str
    cache_build_seconds: float
    cache_seconds_per_pair: float
    seconds: float
    seconds_per_step: float | None    # None when this call trained no step (e.g. a finished --resume)
    best: dict | None = None          # checkpoint_best.pt: step, min_score and its validation figures

    def to_dict(self) -> dict:
        return asdict(self)


# ----------------------------------------------------------------------------------------- helpers


def _device(name: str) -> torch.device:
    from ..conditioned import resolve_device

    return resolve_device(name)


def _settings_hash(cfg: TrainConfig) -> str:
    d = cfg.to_dict()
    for k in _RESUMABLE:
        d["train"].pop(k, None)
    d.pop("out_dir", None)
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _to(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def forward_pair(model: ReasoningModule, batch: dict[str, torch.Tensor], precision: str):
    """Both images through the single-image module in one call → (layers0, layers1)."""
    B = batch["desc_t0"].shape[0]
    dt = torch.cat([batch["desc_t0"], batch["desc_t1"]])
    ds = torch.cat([batch["desc_s0"], batch["desc_s1"]])
    mask = torch.cat([batch["mask0"], batch["mask1"]])
    if precision == "bf16":
        with torch.autocast(device_type=dt.device.type, dtype=torch.bfloat16):
            layers = model(dt, ds, mask)
    else:
        layers = model(dt, ds, mask)
    return [(t[:B], s[:B]) for t, s in layers], [(t[B:], s[B:]) for t, s in layers]


@torch.no_grad()
def evaluate(model: ReasoningModule | None, dataset: PairDataset, criterion: DualSoftmaxLoss,
             device: torch.device, precision: str, batch_size: int, max_pairs: int,
             target_correct: int | None = None, keep_all_correct: bool = False,
             pose: bool = False) -> dict[str, Any]:
    """Validation loss per layer and product-MNN precision/recall of the last layer (``model=None``:
    the raw, L2-normalised input descriptors — no loss).

    With ``target_correct`` (the raw descriptors' correct MNN count on the same pairs) the match-time
    threshold ``val_min_score`` on ``C_f`` is calibrated (:func:`calibrate_min_score`: the most precise
    threshold keeping at least that many correct matches) and the precision / recall / counts at it are
    reported as ``val_*_at_min_score``; ``keep_all_correct`` calibrates it to keep every correct match of
    this model's instead (:mod:`.selection`). ``pose``: relative-pose AUC@5/10/20 (``val_auc``, %) of the MNN
    matches on the pairs that have cameras (:mod:`.val_pose`), ``val_pose_pairs`` of them."""
    n = min(len(dataset), max_pairs)
    # an evenly spaced subset, so that every validation source is represented
    chosen = np.unique(np.linspace(0, len(dataset) - 1, n).round().astype(int)).tolist() if n else []
    n = len(chosen)
    counts = {"correct": 0, "predicted": 0, "gt": 0}
    scores: list[torch.Tensor] = []
    corrects: list[torch.Tensor] = []
    layer_sums, total_matches = None, 0.0
    pose_errors: list[float] = []
    was_training = model.training if model is not None else False
    if model is not None:
        model.eval()
    for start in range(0, n, batch_size):
        batch = _to(collate([dataset[i] for i in chosen[start:start + batch_size]]), device)
        m0, m1 = batch["mask0"], batch["mask1"]
        if model is None:
            nt = torch.nn.functional.normalize
            last = (nt(batch["desc_t0"], dim=-1), nt(batch["desc_s0"], dim=-1),
                    nt(batch["desc_t1"], dim=-1), nt(batch["desc_s1"], dim=-1))
        else:
            l0, l1 = forward_pair(model, batch, precision)
            out = criterion(l0, l1, batch["matches0"], m0, m1, batch["matches1"])
            k = float(out["n_matches"])
            layer_sums = out["layers"] * k if layer_sums is None else layer_sums + out["layers"] * k
            total_matches += k
            last = (l0[-1][0], l0[-1][1], l1[-1][0], l1[-1][1])
        sim = product_similarity(*last)
        pred = mutual_nearest(sim, m0, m1)
        for key, v in match_counts(pred, batch["matches0"]).items():
            counts[key] += v
        sc, ok = predicted_scores(sim, pred, batch["matches0"])
        scores.append(sc.cpu())
        corrects.append(ok.cpu())
        if pose:
            pose_errors += _pose_errors(dataset, chosen[start:start + batch_size], batch, pred)
    if model is not None and was_training:
        model.train()
    p, r = precision_recall(counts)
    res: dict[str, Any] = {"val_precision": p, "val_recall": r, "val_pairs": n, **{f"val_{k}": v for k, v in counts.items()}}
    if keep_all_correct:
        target_correct = counts["correct"]
    if pose:
        res["val_pose_pairs"] = len(pose_errors)
        res["val_auc"] = auc_of(pose_errors)
    if target_correct is not None and scores:
        sc, ok = torch.cat(scores), torch.cat(corrects)
        t = calibrate_min_score(sc, ok, int(target_correct))
        kept = sc >= t if t is not None else torch.ones_like(ok)
        c_at, p_at = int((ok & kept).sum()), int(kept.sum())
        res.update({"val_min_score": t, "val_correct_at_min_score": c_at, "val_predicted_at_min_score": p_at,
                    "val_precision_at_min_score": c_at / p_at if p_at else 0.0,
                    "val_recall_at_min_score": c_at / counts["gt"] if counts["gt"] else 0.0})
    if layer_sums is not None:
        layers = (layer_sums / max(total_matches, 1.0)).tolist()
        res["val_loss"] = float(np.mean(layers))
        res["val_layers"] = layers
    return res


def _pose_errors(dataset: PairDataset, items: list[int], batch: dict[str, torch.Tensor],
                 pred: torch.Tensor) -> list[float]:
    """Pose errors (deg) of the pairs of ``items`` that have cameras, from their predicted matches."""
    out = []
    for b, item in enumerate(items):
        geo = dataset.geometry(item)
        if geo is not None:
            out.append(pair_pose_error(batch["kpts0"][b].cpu().numpy(), batch["kpts1"][b].cpu().numpy(),
                                       pred[b].cpu().numpy(), *geo))
    return out


def _best_summary(path: Path) -> dict | None:
    if not path.is_file():
        return None
    from ..checkpoint import read_checkpoint

    extra = read_checkpoint(path)["extra"]
    keys = ("step", "min_score", "val_precision", "val_recall", "val_correct", "val_precision_at_min_score",
            "val_recall_at_min_score", "val_correct_at_min_score", "val_loss", "val_auc")
    return {k: extra.get(k) for k in keys}


def _selection_score(val: dict | None, select: str, ref: Reference | None = None) -> float | None:
    """Lower is better: the validation loss, or minus the last layer's product-MNN precision (at the
    calibrated ``min_score`` for ``calibrated_precision``), or minus the gain over step 0 ``ref``
    (``precision_and_correct``, :mod:`.selection`; ``None`` = not eligible)."""
    if not val:
        return None
    if select == "precision_and_correct":
        gain = selection_gain(val, ref) if ref is not None and "val_correct" in val else None
        return -gain if gain is not None else None
    if select == "loss":
        return val.get("val_loss")
    key = "val_precision_at_min_score" if select == "calibrated_precision" else "val_precision"
    return -float(val[key]) if key in val else None


def _rng_state() -> dict:
    return {"torch": torch.get_rng_state(), "numpy": json.dumps(_np_state()), "python": json.dumps(random.getstate())}


def _np_state() -> list:
    st = np.random.get_state()
    return [st[0], st[1].tolist(), int(st[2]), int(st[3]), float(st[4])]


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    s = json.loads(state["numpy"])
    np.random.set_state((s[0], np.array(s[1], dtype=np.uint32), s[2], s[3], s[4]))
    py = json.loads(state["python"])
    random.setstate((py[0], tuple(py[1]), py[2]))


def _read_log(path: Path, upto_step: int) -> list[dict]:
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text().splitlines():
        if line.strip():
            row = json.loads(line)
            if row.get("step", 0) <= upto_step:
                rows.append(row)
    return rows


def plot_curves(rows: list[dict], path: Path) -> Path | None:
    """Loss (train, val) and val precision/recall against the step → PNG."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover - matplotlib is in the pinned env
        log.warning("matplotlib missing: no loss curve")
        return None
    tr = [r for r in rows if r.get("type") == "train"]
    va = [r for r in rows if r.get("type") == "val"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    ax = axes[0]
    if tr:
        ax.plot([r["step"] for r in tr], [r["loss"] for r in tr], label="train (mean of layers)", lw=1)
        ax.plot([r["step"] for r in tr], [r["layers"][-1] for r in tr], label="train (last layer)", lw=1, alpha=0.7)
    if va and "val_loss" in va[0]:
        ax.plot([r["step"] for r in va], [r["val_loss"] for r in va], "o-", label="val (mean of layers)")
    ax.set_xlabel("step")
    ax.set_ylabel("dual-softmax NLL")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend()
    ax = axes[1]
    if va:
        ax.plot([r["step"] for r in va], [r["val_precision"] for r in va], "o-", label="precision (MNN)")
        ax.plot([r["step"] for r in va], [r["val_recall"] for r in va], "s-", label="recall (MNN)")
        cal = [r for r in va if "val_precision_at_min_score" in r]
        if cal:
            ax.plot([r["step"] for r in cal], [r["val_precision_at_min_score"] for r in cal], "^-", c="C2",
                    label="precision at the calibrated min_score\n(select: calibrated_precision → as many correct as raw;\nprecision_and_correct → all of its own correct)")
    raw = [r for r in rows if r.get("type") == "raw"]
    if raw:
        ax.axhline(raw[-1]["val_precision"], ls="--", c="C0", alpha=0.6, label="precision, raw descriptors")
        ax.axhline(raw[-1]["val_recall"], ls="--", c="C1", alpha=0.6, label="recall, raw descriptors")
    ax.set_xlabel("step")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# -------------------------------------------------------------------------------------------- train


def train(cfg: TrainConfig, resume: bool = False, progress: bool = True) -> TrainReport:
    """Train the reasoning module described by ``cfg``; see the module docstring for the outputs."""
    t_start = time.perf_counter()
    tc = cfg.train
    if tc.threads:
        torch.set_num_threads(int(tc.threads))
    device = _device(tc.device)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    state_path, ckpt_path, best_path = out / "train_state.pt", out / "checkpoint.pt", out / "checkpoint_best.pt"
    log_path = out / "log.jsonl"

    state = None
    if resume:
        if not state_path.is_file():
            raise CheckpointError(f"--resume: no training state {state_path} (run without --resume first)")
        state = torch.load(state_path, map_location="cpu", weights_only=True)
        if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
            raise CheckpointError(f"{state_path} is not a semcond training state file")
        if state.get("settings") != _settings_hash(cfg):
            raise InputError(f"--resume: the config differs from the one {state_path} was trained with "
                             f"(only train.{', train.'.join(_RESUMABLE)} may change); use another out_dir "
                             "to train with new settings")
    elif state_path.is_file():
        log.warning("%s exists: starting from scratch (use --resume to continue)", state_path)

    cache: CacheInfo = build_pair_cache(cfg, progress=progress, device=str(device))
    table = pair_table(cache.path)
    train_idx, val_idx = split_pairs(table, [s.split for s in cfg.data.sources], cfg.data.val_fraction,
                                     cfg.data.seed)
    if not train_idx:
        raise InputError(f"pair cache {cache.path} has no training pair with ground-truth matches")
    n_kp = cfg.data.num_keypoints or cfg.data.top_k
    ds_train = PairDataset(cache.path, train_idx, n_kp)
    ds_val = PairDataset(cache.path, val_idx, n_kp) if val_idx else None
    log.info("pairs: %d train, %d val (%d keypoints per image)", len(train_idx), len(val_idx), n_kp)

    torch.manual_seed(tc.seed)
    rcfg = ReasoningConfig(texture_dim=cache.texture_dim, semantic_dim=cache.semantic_dim, **asdict(cfg.model))
    model = ReasoningModule(rcfg).to(device)
    optim = torch.optim.Adam(model.parameters(), lr=tc.lr)
    criterion = DualSoftmaxLoss(LossConfig(temperature=cfg.loss.temperature, dustbin=cfg.loss.dustbin,
                                           negative_weight=cfg.loss.negative_weight))
    start_step, best_val = 0, math.inf
    if state is not None:
        model.load_state_dict(state["model"])
        optim.load_state_dict(state["optimizer"])
        start_step = int(state["step"])
        best_val = float(state.get("best_val", math.inf))
        _set_rng_state(state["rng"])
        log.info("resuming from step %d (%s)", start_step, state_path)
    identity = cache.identity
    rows = _read_log(log_path, start_step) if resume else []
    log_path.write_text("".join(json.dumps(r) + "\n" for r in rows))

    def write_row(row: dict) -> None:
        rows.append(row)
        with open(log_path, "a") as f:
            f.write(json.dumps(row) + "\n")

    raw_rows = [r for r in rows if r.get("type") == "raw"]
    if ds_val is not None and not raw_rows:
        raw = evaluate(None, ds_val, criterion, device, tc.precision, tc.batch_size, tc.val_max_pairs)
        write_row({"type": "raw", "step": 0, **raw})
        raw_rows = [raw]
        log.info("raw descriptors on val: precision %.3f recall %.3f", raw["val_precision"], raw["val_recall"])
    target = int(raw_rows[-1]["val_correct"]) if raw_rows else None

    strict = tc.select == "precision_and_correct"

    def validate_now() -> dict:
        return evaluate(model, ds_val, criterion, device, tc.precision, tc.batch_size, tc.val_max_pairs, target,
                        keep_all_correct=strict, pose=strict)

    step0 = next((r for r in rows if r.get("type") == "val" and r.get("step") == 0), None)
    ref = Reference.of(step0) if step0 is not None else None

    def save(step: int, val: dict | None) -> None:
        nonlocal best_val
        extra = {"step": step, "cache_key": cache.key, "config": cfg.to_dict(), **(val or {})}
        t = (kept_min_score(val) if strict else val.get("val_min_score")) if val else None
        if t is not None:
            extra["min_score"] = float(t)  # the matcher's default threshold (methods.py)
        save_checkpoint(ckpt_path, model, identity, extra=extra)
        score = _selection_score(val, tc.select, ref)
        if score is not None and score < best_val:
            best_val = score
            save_checkpoint(best_path, model, identity, extra=extra)
        tmp = state_path.with_name(state_path.name + ".tmp")
        torch.save({"format": STATE_FORMAT, "version": STATE_VERSION, "step": step, "settings": _settings_hash(cfg),
                    "model": model.state_dict(), "optimizer": optim.state_dict(), "rng": _rng_state(),
                    "best_val": best_val}, tmp)
        tmp.replace(state_path)

    if ds_val is not None and start_step == 0:
        val0 = validate_now()
        write_row({"type": "val", "step": 0, **val0})
        ref = Reference.of(val0)
        save(0, val0)  # the initial weights compete for checkpoint_best.pt too

    from tqdm import tqdm

    model.train()
    stream = batches(len(ds_train), tc.batch_size, tc.seed, start_step)
    window: list[tuple[float, list[float]]] = []
    last_val: dict | None = None
    t_loop = time.perf_counter()
    bar = tqdm(total=tc.steps, initial=start_step, desc="train", unit="step", disable=not progress,
               dynamic_ncols=True)
    step = start_step
    for step in range(start_step + 1, tc.steps + 1):
        batch = _to(collate([ds_train[i] for i in next(stream)]), device)
        l0, l1 = forward_pair(model, batch, tc.precision)
        res = criterion(l0, l1, batch["matches0"], batch["mask0"], batch["mask1"], batch["matches1"])
        optim.zero_grad(set_to_none=True)
        res["total"].backward()
        if tc.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
        optim.step()
        loss = float(res["total"].detach())
        if not math.isfinite(loss):
            raise InputError(f"training diverged at step {step} (loss {loss}); lower train.lr or use fp32")
        window.append((loss, res["layers"].detach().cpu().tolist()))
        bar.update(1)
        if step % tc.log_every == 0 or step == tc.steps:
            mean_layers = np.mean([w[1] for w in window], axis=0).tolist()
            write_row({"type": "train", "step": step, "loss": float(np.mean([w[0] for w in window])),
                       "layers": mean_layers, "lr": tc.lr, "n_matches": float(res["n_matches"]),
                       "time": time.perf_counter() - t_start})
            bar.set_postfix(loss=f"{rows[-1]['loss']:.3f}")
            window = []
        val = None
        if ds_val is not None and (step % tc.val_every == 0 or step == tc.steps):
            val = validate_now()
            write_row({"type": "val", "step": step, **val})
            last_val = val
            log.info("step %d: val loss %.4f precision %.3f recall %.3f (at min_score %s: precision %.3f)",
                     step, val["val_loss"], val["val_precision"], val["val_recall"], val.get("val_min_score"),
                     val.get("val_precision_at_min_score", float("nan")))
        if step % tc.checkpoint_every == 0 or step == tc.steps:
            save(step, val)
    bar.close()
    if step == start_step:  # nothing to do (already trained that far): still leave a checkpoint
        save(step, None)
    loop_s = time.perf_counter() - t_loop
    n_done = max(step - start_step, 0)
    plot = plot_curves(rows, out / "loss_curve.png")
    trains = [r for r in rows if r.get("type") == "train"]
    vals = [r for r in rows if r.get("type") == "val"]
    raws = [r for r in rows if r.get("type") == "raw"]
    last_val = last_val or (vals[-1] if vals else None)
    report = TrainReport(
        out_dir=str(out), checkpoint=str(ckpt_path), best_checkpoint=str(best_path) if best_path.is_file() else None,
        log=str(log_path), plot=str(plot) if plot else None, start_step=start_step, steps=step,
        train_loss=float(trains[-1]["loss"]) if trains else float("nan"),
        val_loss=last_val.get("val_loss") if last_val else None,
        val_precision=last_val.get("val_precision") if last_val else None,
        val_recall=last_val.get("val_recall") if last_val else None,
        raw_val_precision=raws[-1]["val_precision"] if raws else None,
        raw_val_recall=raws[-1]["val_recall"] if raws else None,
        n_train_pairs=len(train_idx), n_val_pairs=len(val_idx), cache=str(cache.path),
        cache_build_seconds=cache.build_seconds, cache_seconds_per_pair=cache.seconds_per_pair,
        seconds=time.perf_counter() - t_start, seconds_per_step=loop_s / n_done if n_done else None,
        best=_best_summary(best_path))
    (out / "report.json").write_text(json.dumps(report.to_dict(), indent=1) + "\n")
    ds_train.close()
    if ds_val is not None:
        ds_val.close()
    return report


def cli_train(args: argparse.Namespace) -> int:
    """``semcond train CONFIG [--resume]``."""
    cfg = load_config(args.config)
    report = train(cfg, resume=bool(getattr(args, "resume", False)))
    log.info("trained %d steps (%s s/step): train loss %.4f, val loss %s, val precision/recall %s/%s "
             "(raw descriptors %s/%s); checkpoint %s", report.steps - report.start_step, _fmt(report.seconds_per_step),
             report.train_loss, _fmt(report.val_loss), _fmt(report.val_precision), _fmt(report.val_recall),
             _fmt(report.raw_val_precision), _fmt(report.raw_val_recall), report.checkpoint)
    return 0


def _fmt(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.3f}"
