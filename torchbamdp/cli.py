"""The ``torchbamdp`` command line."""

from __future__ import annotations

import argparse
import sys

import torch

__all__ = ["main"]


class _UsageError(Exception):
    pass


def _demo(args: argparse.Namespace) -> int:
    """The EKF tracking the unknown mass of the 1D system under a proportional controller."""
    from .filters import EKF
    from .scenarios import default_scenario

    torch.set_num_threads(1)
    sc = default_scenario().replace(process_noise_std=args.process_noise)
    model, truth_model = sc.make_model(), sc.make_model(for_filter=False)
    ekf = EKF(model)
    gen = torch.Generator().manual_seed(args.seed)
    b = sc.initial_belief(args.trials)
    s = sc.sample_true_state(args.trials, generator=gen, model=model)
    noise = torch.Generator().manual_seed(args.seed + 1)
    print(f"1D double integrator, {args.trials} trials, process noise {args.process_noise}, "
          f"prior mass 5 +- {sc.param_std[0]:.2f}")
    print("true masses: " + " ".join(f"{v:.2f}" for v in s[:, 2].tolist()))
    print(f"{'step':>4}  " + "  ".join(f"{'m_hat +- std':>15}" for _ in range(args.trials)))
    for t in range(args.steps + 1):
        if t % max(1, args.steps // 10) == 0:
            std = b.std()[:, 2]
            print(f"{t:>4}  " + "  ".join(f"{m:7.3f} +- {sd:5.3f}" for m, sd in zip(b.mean[:, 2].tolist(),
                                                                                     std.tolist())))
        if t == args.steps:
            break
        u = (-4.0 * b.mean[:, 1:2]).clamp(-300, 300)
        s = truth_model.dynamics(s, u)
        s[:, :2] += sc.process_noise_std * torch.randn(args.trials, 2, generator=noise, dtype=s.dtype)
        b = ekf.step(b, u, truth_model.observe(s, u))
    err = (b.mean[:, 2] - s[:, 2]).abs()
    print(f"final |m_hat - m|: mean {err.mean():.4f}, max {err.max():.4f}")
    return 0


def _positive_int(name: str):
    def conv(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} expects an integer >= 1, got {text!r}") from None
        if v < 1:
            raise argparse.ArgumentTypeError(f"{name} expects an integer >= 1, got {v}")
        return v
    return conv


def _nonneg_float(name: str):
    def conv(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} expects a number >= 0, got {text!r}") from None
        if not v >= 0 or v == float("inf"):
            raise argparse.ArgumentTypeError(f"{name} expects a finite number >= 0, got {text}")
        return v
    return conv


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit status 2
        sys.stderr.write(f"torchbamdp: error: {message}\n")
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="torchbamdp", description="Simultaneous active parameter estimation and control "
                                               "(Bayes-adaptive MDP, EKF + MCTS-DPW / MPC).")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    d = sub.add_parser("demo", help="the EKF tracking the unknown mass of the 1D system under a P controller")
    d.add_argument("--trials", type=_positive_int("--trials"), default=4, help="trials side by side (default 4)")
    d.add_argument("--steps", type=_positive_int("--steps"), default=50, help="closed-loop steps (default 50)")
    d.add_argument("--process-noise", type=_nonneg_float("--process-noise"), default=0.1,
                   help="process noise sigma on (v, p) (default 0.1)")
    d.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    d.set_defaults(func=_demo)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except _UsageError as e:
        sys.stderr.write(f"torchbamdp: error: {e}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("torchbamdp: interrupted\n")
        return 130


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
