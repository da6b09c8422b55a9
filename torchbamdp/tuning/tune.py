"""``tune``: gradient-based tuning of a policy's parameters on an :class:`Objective`."""

from __future__ import annotations

import copy
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ..belief import Belief
from ..random import RowRNG
from .objective import Objective

__all__ = ["tune", "TuningResult", "TuningInterrupted", "OPTIMIZERS", "sample_beliefs", "policy_params"]

OPTIMIZERS = ("adam", "sgd", "lbfgs")
_VALIDATION_SEED_OFFSET = 1_000_003  # validation draws never coincide with a training step's draws


@dataclass(frozen=True)
class TuningResult:
    """What :func:`tune` found.

    Attributes:
        policy: a copy of the policy holding the best parameters (by the validation return).
        params: the best parameters as plain data (``policy.gains()``, what ``save_policy`` writes).
        best_step: the optimiser step whose parameters were best (0: the start).
        best_return: their mean discounted return on the validation draws (real clip).
        initial_return: the start parameters' return on the same validation draws.
        history: pandas DataFrame, one row per optimiser step: step, loss, grad_norm, skipped, val_return
            (NaN between evaluations), transitions, wall_s, and every parameter as ``param.<name>[i]``.
        log_path: the ``/tuning`` MCAP file, or None.
    """

    policy: object
    params: dict
    best_step: int
    best_return: float
    initial_return: float
    history: object
    log_path: Path | None = None
    config: dict = field(default_factory=dict)
    interrupted: bool = False


class TuningInterrupted(KeyboardInterrupt):
    """Ctrl-C (or SIGTERM turned into it) during :func:`tune`: ``result`` holds the best validated
    parameters found so far (``result.interrupted`` is True), so they can still be saved."""

    def __init__(self, result: TuningResult) -> None:
        super().__init__("tuning interrupted")
        self.result = result


def policy_params(policy) -> dict[str, list[float]]:
    """Every trainable parameter of ``policy`` flattened, by name (what the history and the log hold)."""
    return {n: p.detach().flatten().tolist() for n, p in policy.named_parameters() if p.requires_grad}


def _snapshot(policy) -> dict[str, torch.Tensor]:
    return {n: p.detach().clone() for n, p in policy.named_parameters() if p.requires_grad}


def sample_beliefs(pool: Belief, rng: RowRNG) -> Belief:
    """One belief per row of ``rng`` drawn uniformly from ``pool`` (with replacement)."""
    n = pool.batch_size
    if n == 1:
        return pool.expand(rng.batch_size)
    idx = rng.integers((41,), torch.full((rng.batch_size,), n, dtype=torch.int64, device=rng.keys.device))
    return pool[idx]


def _progress(total: int, enabled: bool, desc: str):
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is a core dependency
        return None
    return tqdm(total=total, desc=desc, unit="step", file=sys.stderr, dynamic_ncols=True, leave=False)


def tune(policy, objective: Objective, *, steps: int = 200, lr: float = 0.05, batch: int = 256, seed: int = 0,
         optimizer: str = "adam", clip_grad: float | None = None, beliefs: Belief | None = None,
         log: bool | str | Path = True, eval_every: int | None = None, eval_batch: int | None = None,
         progress: bool = True) -> TuningResult:
    """Maximise ``objective``'s expected discounted return over ``policy``'s ``nn.Parameter``\\ s.

    Every optimiser step draws ``batch`` start beliefs from ``beliefs`` and one fresh set of random numbers
    (a :class:`~torchbamdp.RowRNG` keyed from ``seed`` and the step), then evaluates the loss and its
    pathwise gradient on those draws (common random numbers: L-BFGS's line search re-evaluates on the same
    draws). Steps whose gradient is not finite are skipped and marked in the history. Every ``eval_every``
    steps the parameters are scored on fixed validation draws (another seed, the real clip at ``u_max``);
    the best scored parameters are returned, since the last step's are as noisy as its batch.

    Args:
        policy: an ``nn.Module`` with ``action(mean, cov, *, smooth)`` (a
            :class:`~torchbamdp.planners.PositionController` or
            :class:`~torchbamdp.planners.BeliefFeedbackPolicy`); tuned in place.
        objective: :class:`Objective` (its ``config.mode`` picks belief MDP or closed loop).
        steps: optimiser steps. lr: learning rate. batch: start beliefs per step.
        seed: the seed of every draw (tuning and validation).
        optimizer: ``"adam"`` (default), ``"sgd"`` or ``"lbfgs"``.
        clip_grad: clip the gradient norm to this value (None: no clipping).
        beliefs: the pool of start beliefs (e.g. :func:`beliefs_from_logs`); default ``objective.start``.
        log: ``True`` (default) writes ``tuning.mcap`` in a new folder under ``default_runs_dir()``, a path
            writes that file, ``False`` nothing.
        eval_every: validation interval (default ``max(1, steps // 10)``). eval_batch: validation beliefs
            (default ``batch``).
        progress: show a tqdm progress bar on stderr.

    Raises:
        TuningInterrupted: (a KeyboardInterrupt) on Ctrl-C, with the best validated parameters so far in
            ``.result``; the policy holds them too.
    """
    if optimizer not in OPTIMIZERS:
        raise ValueError(f"optimizer: expected one of {OPTIMIZERS}, got {optimizer!r}")
    for name, v in (("steps", steps), ("batch", batch)):
        if not (isinstance(v, int) and v >= 1):
            raise ValueError(f"{name}: expected an integer >= 1, got {v!r}")
    if not (isinstance(lr, (int, float)) and lr > 0 and math.isfinite(lr)):
        raise ValueError(f"lr: expected a positive number, got {lr!r}")
    if clip_grad is not None and not (clip_grad > 0):
        raise ValueError(f"clip_grad: expected None or a positive number, got {clip_grad!r}")
    pool = beliefs if beliefs is not None else objective.start
    if pool is None:
        raise ValueError("beliefs: expected a Belief pool (the objective has no default start beliefs)")
    pool.validate(name="beliefs", s_dim=objective.model.s_dim)
    params = [p for p in policy.parameters() if p.requires_grad]
    if not params:
        raise ValueError(f"policy: {type(policy).__name__} has no trainable parameters")
    for name, v in (("eval_every", eval_every), ("eval_batch", eval_batch)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
            raise ValueError(f"{name}: expected None or an integer >= 1, got {v!r}")
    eval_every = max(1, steps // 10) if eval_every is None else int(eval_every)
    eval_batch = batch if eval_batch is None else int(eval_batch)
    if optimizer == "adam":
        opt = torch.optim.Adam(params, lr=lr)
    elif optimizer == "sgd":
        opt = torch.optim.SGD(params, lr=lr)
    else:
        opt = torch.optim.LBFGS(params, lr=lr, max_iter=5, line_search_fn="strong_wolfe")
    gen = torch.Generator().manual_seed(seed)
    vgen = torch.Generator().manual_seed(seed + _VALIDATION_SEED_OFFSET)
    vrng = RowRNG.from_generator(vgen, eval_batch)
    vbel = sample_beliefs(pool, vrng)

    def validate() -> float:
        with torch.no_grad():
            return float(objective.returns(policy, vbel, vrng, smooth=False).mean())

    cfg = {"tuning": {"steps": steps, "lr": lr, "batch": batch, "seed": seed, "optimizer": optimizer,
                      "clip_grad": clip_grad, "eval_every": eval_every, "eval_batch": eval_batch,
                      "start_beliefs": pool.batch_size},
           "objective": objective.config_dict(), "policy": policy.config_dict(), "model": objective.model.config()}
    writer = None
    log_path = None
    if log is not False:
        from .log import TuningWriter

        if log is True:
            from ..recording.writer import default_runs_dir, run_folder_name

            log_path = default_runs_dir() / run_folder_name(f"tuning-{type(objective.model).__name__}",
                                                            type(policy).__name__, seed=seed) / "tuning.mcap"
        else:
            log_path = Path(log)
        writer = TuningWriter(log_path, config=cfg, run_info={"seed": seed})
    rows = []
    best = (validate(), 0, _snapshot(policy))
    initial_return = best[0]
    bar = _progress(steps, progress, f"tune {type(policy).__name__}")
    t0 = time.perf_counter()
    transitions = 0
    status = "complete"
    interrupted = False
    try:
        for step in range(1, steps + 1):
            rng = RowRNG.from_generator(gen, batch)
            start = sample_beliefs(pool, rng)
            last: dict = {}

            def closure():
                opt.zero_grad(set_to_none=True)
                loss = objective.loss(policy, start, rng)
                loss.backward()
                last["loss"] = float(loss.detach())
                return loss

            if optimizer == "lbfgs":
                n_eval = [0]

                def counted():
                    n_eval[0] += 1
                    return closure()

                opt.step(counted)
                transitions += n_eval[0] * batch * objective.transitions_per_row
                gnorm = float(torch.sqrt(sum((p.grad ** 2).sum() for p in params if p.grad is not None)))
                skipped = not math.isfinite(gnorm)
            else:
                closure()
                transitions += batch * objective.transitions_per_row
                grads = [p.grad for p in params if p.grad is not None]
                gnorm = float(torch.sqrt(sum((g ** 2).sum() for g in grads))) if grads else 0.0
                skipped = not math.isfinite(gnorm) or not math.isfinite(last["loss"])
                if not skipped:
                    if clip_grad is not None:
                        torch.nn.utils.clip_grad_norm_(params, clip_grad)
                    opt.step()
            val = math.nan
            if step % eval_every == 0 or step == steps:
                val = validate()
                if val > best[0]:
                    best = (val, step, _snapshot(policy))
            row = {"step": step, "loss": last.get("loss", math.nan), "grad_norm": gnorm, "skipped": skipped,
                   "val_return": val, "transitions": transitions, "wall_s": time.perf_counter() - t0}
            pp = policy_params(policy)
            rows.append({**row, **{f"param.{n}[{i}]": v for n, vals in pp.items() for i, v in enumerate(vals)}})
            if writer is not None:
                writer.write_step({**row, "params": pp})
            if bar is not None:
                bar.set_postfix(loss=f"{row['loss']:.4g}", best=f"{best[0]:.4g}", refresh=False)
                bar.update(1)
    except KeyboardInterrupt:
        status = "interrupted"
        interrupted = True
    except BaseException as e:
        status = f"error: {type(e).__name__}"
        raise
    finally:
        if bar is not None:
            bar.close()
        if writer is not None:
            writer.close(status=status, best_step=best[1], best_return=best[0], initial_return=initial_return)
    import pandas as pd

    with torch.no_grad():
        for n, p in policy.named_parameters():
            if n in best[2]:
                p.copy_(best[2][n])
    best_policy = copy.deepcopy(policy)
    gains = best_policy.gains() if hasattr(best_policy, "gains") else policy_params(best_policy)
    result = TuningResult(policy=best_policy, params=gains, best_step=best[1], best_return=best[0],
                          initial_return=initial_return, history=pd.DataFrame(rows), log_path=log_path, config=cfg,
                          interrupted=interrupted)
    if interrupted:  # the best validated parameters so far travel with the interrupt
        raise TuningInterrupted(result)
    return result

