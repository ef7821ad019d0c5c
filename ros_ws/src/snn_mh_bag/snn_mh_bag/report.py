"""Reports from bags: bag_report, bag_compare, bag_reeval.

bag_report BAG [--out DIR]        episodes.csv, summary.json, reward_curve.png (as the live run
                                  wrote them) + validation.csv, acceptance.png, chain_trace.png,
                                  test_returns.png
bag_compare BAG [BAG ...] --out compare.png
bag_reeval (BAG | best_params.json) [--seeds FIRST:STOP] [--env ENV_ID]
bag_check BAG [BAG ...]           recorded vs published message counts per topic (exit 1: missing
                                  messages; 2: a bag it cannot read, e.g. never closed, or
                                  bags of different runs)
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from snn_mh_bag import bag_run
from snn_mh_core import best_params
from snn_mh_core.best_params import constrained_values
from snn_mh_core.run_folder import (
    MOVING_AVERAGE_WIDTH,
    budget_line,
    moving_average,
    plot_reward_curve,
    write_episodes_csv,
    write_validation_csv,
)
from snn_mh_core.seeds import seeds_for_test


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def write_report(bag, out: str | Path) -> dict:
    """The run folder's report from its bag alone (or from the bags of a resumed run, in order)."""
    run = bag_run.load(bag)
    try:
        run.chains  # the replay, which also finds the requests the sampler never sent
    finally:
        say_skipped(run)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    s = bag_run.summary(run)
    s["skipped_messages"] = run.skipped
    s["source"] = "rebuilt from bag " + ", ".join(str(b.resolve()) for b in bag_run.bag_list(bag))
    (out / "summary.json").write_text(json.dumps(s, indent=2, allow_nan=False) + "\n")
    (out / "best_params.json").write_text(json.dumps(bag_run.best_params(run), indent=2) + "\n")
    write_episodes_csv(out / "episodes.csv", run.rows)
    write_validation_csv(out / "validation.csv", run.validation_rows)
    title = f"{s['env_id']} seed {s['seed']} (ros2)"
    plot_reward_curve(out / "reward_curve.png", [r.episode_return for r in run.rows], title)
    plot_acceptance(out / "acceptance.png", run, title)
    chain = bag_run.chain_of(run, s["best_proposal_id"])  # the chain of the run's best
    plot_chain_trace(
        out / "chain_trace.png",
        run,
        title
        if bag_run.run_chains(run) == 1
        else f"{title}, chain {chain} of {bag_run.run_chains(run)}",
        chain,
    )
    plot_test(out / "test_returns.png", run, s, title)
    return s


def say_skipped(run) -> None:
    """One line on stderr for what the bag holds that is not the run's: junk on a contract
    topic, requests another node sent."""
    say_skipped_of(run.skipped, "bag_report")


def say_skipped_of(skipped: dict, tool: str) -> None:
    if skipped:
        details = ", ".join(f"{n} on {key}" for key, n in sorted(skipped.items()))
        print(
            f"{tool}: skipped {sum(skipped.values())} message(s) that are not the "
            f"run's ({details})",
            file=sys.stderr,
        )


def plot_acceptance(path, run, title):
    plt = _plt()
    its = sorted(run.decisions)
    acc = np.array([float(run.decisions[i]["accepted"]) for i in its])
    fig, ax = plt.subplots(figsize=(8, 3.5), dpi=100)
    ax.plot(its, np.cumsum(acc) / np.arange(1, acc.size + 1), label="cumulative acceptance rate")
    ax.plot(its, moving_average(acc, 25), label="moving acceptance rate (width 25)")
    ax.set_xlabel("MH iteration")
    ax.set_ylabel("acceptance rate")
    ax.set_ylim(0, 1)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_chain_trace(path, run, title, chain=0):
    """alpha, mu and weight norms of one chain's current sample along the iterations."""
    plt = _plt()
    its, thetas = bag_run.chain_trace(run, chain)
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), dpi=100, sharex=True)
    if len(its):
        values = [constrained_values(run.layout, t) for t in thetas]
        for name, ax in (("alpha", axes[0]), ("mu", axes[1])):
            arr = np.array([v[name] for v in values])
            for k in range(arr.shape[1]):
                ax.plot(its, arr[:, k], label=f"{name}[{k}]")
            ax.set_ylabel(name)
            ax.legend(loc="best", fontsize=8)
        for name in ("W_in", "W_lateral"):
            axes[2].plot(
                its, [np.linalg.norm(np.asarray(v[name])) for v in values], label=f"|{name}|"
            )
        axes[2].set_ylabel("Frobenius norm")
        axes[2].legend(loc="best", fontsize=8)
    axes[2].set_xlabel("MH iteration (current sample W_{n-1})")
    axes[0].set_title(f"chain trace: {title}")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_test(path, run, s, title):
    plt = _plt()
    returns = np.asarray(run.test_returns)
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    if returns.size:
        ax.hist(returns, bins=20, color="tab:green", alpha=0.8)
        ax.axvline(returns.mean(), color="k", lw=2, label=f"mean {returns.mean():.1f}")
    if s["reward_threshold"] is not None:
        ax.axvline(
            s["reward_threshold"],
            color="tab:red",
            ls="--",
            label=f"threshold {s['reward_threshold']:g}",
        )
    ax.set_xlabel("test episode return")
    ax.set_ylabel("episodes")
    ax.set_title(f"test of the chosen best ({returns.size} episodes): {title}", fontsize=9)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_compare(path, bags):
    """Moving-average reward curves of several runs, one panel per environment."""
    plt = _plt()
    runs = [(b, bag_run.load(b)) for b in bags]
    envs = sorted({r.plant.get("env_id") for _, r in runs})
    fig, axes = plt.subplots(1, len(envs), figsize=(6 * len(envs), 4), dpi=100, squeeze=False)
    for ax, env in zip(axes[0], envs):
        for bag, r in runs:
            if r.plant.get("env_id") != env:
                continue
            returns = [row.episode_return for row in r.rows]
            s = bag_run.summary(r)
            ax.plot(
                np.arange(1, len(returns) + 1),
                moving_average(returns),
                label=(
                    f"seed {s['seed']} ({Path(bag).parent.name}) "
                    f"test {s['test_mean_return'] or float('nan'):.0f}"
                ),
            )
        ax.set_title(env)
        ax.set_xlabel("training episode")
        ax.set_ylabel(f"return, moving average (width {MOVING_AVERAGE_WIDTH})")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def reeval(
    source: str | Path, seeds: list[int], env_id: str | None = None, device: dict | None = None
) -> dict:
    """Run the best parameters (from a bag or best_params.json) in-process on the given seeds."""
    from snn_mh_core.episode_runner import EpisodeRunner, run_episode
    from snn_mh_core.lif import DeviceModel, LifNetwork

    sources = bag_run.bag_list(source)
    if len(sources) == 1 and sources[0].suffix == ".json":
        net = best_params.load_best_params(sources[0])
    else:
        net = best_params.from_payload(bag_run.best_params(bag_run.load(sources)), str(source))
    runner = EpisodeRunner(env_id or net.env_id)
    chip = DeviceModel(**device) if device is not None else net.device
    returns = []
    for seed in seeds:
        net_of_seed = LifNetwork(
            net.shape,
            net.theta_array,
            sim_steps=net.sim_steps,
            input_scale=net.input_scale,
            device=chip,
            noise_seed=seed,
        )
        returns.append(
            run_episode(
                runner, lambda o: int(net_of_seed.step(o[None, :])[0][0]), seed
            ).episode_return
        )
    runner.close()
    r = np.asarray(returns)
    threshold = runner.info["reward_threshold"]
    return {
        "env_id": runner.env_id,
        "proposal_id": net.proposal_id,
        "episodes": int(r.size),
        "seeds": {"first": seeds[0], "last": seeds[-1]},
        "mean": float(r.mean()),
        "std": float(r.std()),
        "min": float(r.min()),
        "max": float(r.max()),
        "reward_threshold": threshold,
        "device": chip.as_dict(),
        "solved": bool(threshold is not None and r.mean() >= threshold),
    }


def _bag_errors_exit_2(main):
    """A bag that does not determine its run: a clear error and exit status 2, not a traceback.
    Whatever a bag holds, the tools exit with their documented codes (docs/bags.md): a bag's
    content that none of their checks foresaw is one line and exit 2 as well, never the
    interpreter's traceback and exit 1 (which bag_check uses for "messages missing")."""

    def wrapped(argv=None):
        tool = Path(sys.argv[0]).name
        try:
            return main(argv)
        except (bag_run.BagError, best_params.BestParamsError) as exc:
            print(f"{tool}: {exc}", file=sys.stderr)
            return 2
        except OSError as exc:  # a bag that cannot be read, an --out that cannot be written
            where = f"{exc.filename}: " if exc.filename else ""
            print(f"{tool}: {where}{exc.strerror or exc}", file=sys.stderr)
            return 2
        except (KeyboardInterrupt, SystemExit):
            raise
        except Exception as exc:  # (see above)
            print(
                f"{tool}: cannot read the bag(s) as a run: {type(exc).__name__}: {exc}",
                file=sys.stderr,
            )
            return 2

    return wrapped


@_bag_errors_exit_2
def main_report(argv=None):
    ap = argparse.ArgumentParser(description="rebuild a run's report from its bag alone")
    ap.add_argument(
        "bag", nargs="+", help="bag folder; a resumed run's bags (bag bag.1 ...) in order"
    )
    ap.add_argument("--out", help="output folder (default: <bag>/../report)")
    args = ap.parse_args(argv)
    out = Path(args.out) if args.out else Path(args.bag[0]).resolve().parent / "report"
    s = write_report(args.bag, out)
    print(f"report of {' '.join(args.bag)} -> {out}")
    print(budget_line(s))
    return 0


@_bag_errors_exit_2
def main_check(argv=None):
    ap = argparse.ArgumentParser(
        description="compare a bag's message counts with what the nodes published; exit 1 if "
        "messages are missing, 2 if a bag cannot be read (one never closed: repair it with "
        "bag_recover) or the bags are of different runs"
    )
    ap.add_argument(
        "bag", nargs="+", help="bag folder; a resumed run's bags (bag bag.1 ...) in order"
    )
    ap.add_argument(
        "--exclude",
        action="append",
        default=[],
        help="topic left out on purpose (also matches it in any namespace)",
    )
    args = ap.parse_args(argv)
    check = bag_run.completeness(args.bag)
    say_skipped_of(check["skipped"], "bag_check")  # junk: skipped, counted, no exit code
    excluded = lambda t: any(t == x or t.endswith("/" + x.lstrip("/")) for x in args.exclude)  # noqa: E731
    topics = {
        t: v for t, v in check["topics"].items() if not excluded(t)
    }  # in any worker namespace too
    missing = sum(max(0, v["published"] - v["recorded"]) for v in topics.values())
    print(
        f"bag check {' '.join(args.bag)}: "
        + ", ".join(f"{t} {v['recorded']}/{v['published']}" for t, v in topics.items())
        + f"; missing {missing}"
        + (
            ""
            if check["starts_with_its_run"]
            else " (the bags start in the middle of their run: counted from the first report "
            "of each node they hold; pass all of the run's bags, in order)"
        )
    )
    if missing:
        print(
            f"bag_check: warning: {missing} message(s) the nodes published while recording are "
            f"not in the bag{'s' if len(args.bag) > 1 else ''}",
            file=sys.stderr,
        )
    return 1 if missing else 0


@_bag_errors_exit_2
def main_compare(argv=None):
    ap = argparse.ArgumentParser(
        description="compare the reward curves of several runs from their bags"
    )
    ap.add_argument("bags", nargs="+")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    plot_compare(args.out, args.bags)
    print(f"wrote {args.out}")
    return 0


def _seed_range(text):
    first, _, stop = text.partition(":")
    return list(range(int(first), int(stop)))


@_bag_errors_exit_2
def main_reeval(argv=None):
    ap = argparse.ArgumentParser(
        description="re-run the best parameters of a bag or best_params.json"
    )
    ap.add_argument(
        "source", nargs="+", help="bag folder (a resumed run's bags in order) or best_params.json"
    )
    ap.add_argument(
        "--seeds",
        type=_seed_range,
        default=seeds_for_test(100),
        metavar="FIRST:STOP",
        help="env seeds to run (default: the 100 test seeds)",
    )
    ap.add_argument("--env", default=None, help="override the env id")
    ap.add_argument(
        "--device",
        default=None,
        metavar="JSON",
        help='run on another emulated chip, e.g. \'{"mismatch_std": 0.2, "device_seed": 3}\'',
    )
    args = ap.parse_args(argv)
    print(
        json.dumps(
            reeval(
                args.source, args.seeds, args.env, json.loads(args.device) if args.device else None
            ),
            indent=2,
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main_report())
