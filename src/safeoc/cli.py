"""The ``safeoc`` command: thin wrappers that delegate to the library."""

from __future__ import annotations

import atexit
import errno
import math
import os
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from enum import Enum
from pathlib import Path
from typing import Annotated, Any

import typer
from typer.core import TyperGroup

import safeoc  # registers the environments; its version for --version
from safeoc.checks import Diverged
from safeoc.deep.config import PPOCConfig
from safeoc.io import Interrupted, check_own_output, check_same_run, run_lock
from safeoc.options import ConfigOption, config_options, with_config_options
from safeoc.tabular.config import TabularRunConfig
from safeoc.tabular.soc import SOCConfig

app = typer.Typer(
    rich_markup_mode=None,
    help="safeoc: Safe Option-Critic with a Bellman-style variance of return.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
env_app = typer.Typer(rich_markup_mode=None, help="Inspect the environments.", no_args_is_help=True)
app.add_typer(env_app, name="env")
train_app = typer.Typer(rich_markup_mode=None, help="Train agents.", no_args_is_help=True)
app.add_typer(train_app, name="train")
bench_app = typer.Typer(rich_markup_mode=None, help="Benchmarks.", no_args_is_help=True)
app.add_typer(bench_app, name="bench")
theory_app = typer.Typer(
    rich_markup_mode=None, help="Numerical checks of the paper's theorems.", no_args_is_help=True
)
app.add_typer(theory_app, name="theory")


def shipped_experiments() -> list[str]:
    """The experiment files that ship with safeoc (``src/safeoc/experiments/NAME.toml``)."""
    from importlib.resources import files

    return sorted(
        p.name[: -len(".toml")]
        for p in files("safeoc.experiments").iterdir()
        if p.name.endswith(".toml")
    )


def experiment_title(name: str) -> str:
    from importlib.resources import files

    import tomllib

    return str(
        tomllib.loads(files("safeoc.experiments").joinpath(f"{name}.toml").read_text())["title"]
    )


class ReproduceGroup(TyperGroup):
    """``safeoc reproduce``: its own commands, and every experiment file by name or path."""

    def get_command(self, ctx: Any, cmd_name: str) -> Any:
        found = super().get_command(ctx, cmd_name)
        return found if found is not None else experiment_command(cmd_name)

    def list_commands(self, ctx: Any) -> list[str]:
        return [*super().list_commands(ctx), *shipped_experiments()]


reproduce_app = typer.Typer(
    cls=ReproduceGroup,
    rich_markup_mode=None,
    help="Reproduce the paper's experiments: fourrooms, critic-study, or an experiment file "
    "by name (--list) or path (PATH.toml).",
    invoke_without_command=True,
)
app.add_typer(reproduce_app, name="reproduce")


@reproduce_app.callback()
def reproduce_cb(
    ctx: typer.Context,
    list_: Annotated[bool, Opt("--list", help="List the experiment files that ship.")] = False,
) -> None:
    if list_:
        names = shipped_experiments()
        width = max(map(len, names), default=0)
        for name in names:
            typer.echo(f"{name:{width}s}  {experiment_title(name)}")
        raise typer.Exit(0)
    if ctx.invoked_subcommand is None:
        typer.echo(ctx.get_help())
        raise typer.Exit(0)


plot_app = typer.Typer(
    rich_markup_mode=None, help="Figures of finished work.", no_args_is_help=True
)
app.add_typer(plot_app, name="plot")


VERSIONED_PACKAGES = ("torch", "gymnasium", "mujoco", "numpy", "numba", "ray")


def version_line() -> str:
    """``safeoc X.Y.Z`` and the versions of its main dependencies that are installed (read
    from the installed metadata, without importing them)."""
    from importlib.metadata import PackageNotFoundError, version

    found = []
    for name in VERSIONED_PACKAGES:
        try:
            found.append(f"{name} {version(name)}")
        except PackageNotFoundError:
            continue
    return f"safeoc {safeoc.__version__} ({', '.join(found)}; Python {sys.version.split()[0]})"


def print_version(value: bool) -> None:
    if value:
        typer.echo(version_line())
        raise typer.Exit()


@app.callback()
def main_options(
    version: Annotated[
        bool,
        typer.Option(
            "--version",
            is_eager=True,
            callback=print_version,
            help="Print the versions of safeoc and its main dependencies, then exit.",
        ),
    ] = False,
) -> None:
    """safeoc: Safe Option-Critic with a Bellman-style variance of return."""


class UserError(Exception):
    """A bad value from the user: reported as one line, exit status 2."""


@contextmanager
def stopped_by_ctrl_c(message: Callable[[], str]) -> Iterator[None]:
    """Turn Ctrl-C inside the block into ``Interrupted(message())``: one line, exit 130. (Typer
    would otherwise turn it into a silent exit 130.) Every file is written atomically, so the
    run keeps its last checkpoint; nothing is saved from the interrupted step."""
    try:
        yield
    except KeyboardInterrupt:
        raise Interrupted(message()) from None


BAD_PATH_ERRNOS = frozenset(
    {errno.ENOENT, errno.EACCES, errno.EPERM, errno.EROFS, errno.ENAMETOOLONG}
    | {errno.ENOTDIR, errno.EISDIR, errno.EEXIST, errno.EINVAL}
)
# The extra that installs each optional dependency (pyproject.toml).
OPTIONAL_EXTRAS = {"torch": "deep", "mujoco": "deep", "tensorboard": "deep", "ray": "ray"}
SWEEP_STOP = (
    "stopped: finished runs are kept and unfinished ones resume from their checkpoints when "
    "the same command is launched again"
)


def check_seed(seed: int | None, flag: str = "--seed") -> None:
    """A seed option is a non-negative integer (NumPy's generators take no negative seed)."""
    if seed is not None and seed < 0:
        raise UserError(f"{flag} must be >= 0, got {seed}")


def check_out_folder(
    out: Path | None, own: str | tuple[str, ...], what: str, run: Path | None = None
) -> None:
    """An ``--out`` folder may be new, empty or hold this command's own earlier output (one
    of the files or folders ``own`` there), which is added to or replaced, and, given the
    ``run`` it is of, only that run's (``io.check_same_run`` on the first of ``own``);
    anything else is refused in one line."""
    names = (own,) if isinstance(own, str) else own
    if out is not None:
        try:
            check_own_output(out, lambda f: any((f / n).exists() for n in names), what)
            if run is not None:
                check_same_run(out, names[0], run, what)
        except ValueError as err:
            raise UserError(str(err)) from None


def is_study_summary(summary: dict) -> bool:
    """Whether a ``summary.json`` is a critic study's (its heads and filed checks), not an
    experiment's or another command's."""
    return "targets" in summary and "checks" in summary and "experiment" not in summary


def experiment_of_report(out: Path) -> str | None:
    """The shipped experiment whose title heads ``out/report.md``, if any."""
    path = out / "report.md"
    if not path.is_file():
        return None
    head = path.read_text().partition("\n")[0].removeprefix("# ")
    return next((n for n in shipped_experiments() if experiment_title(n) == head), None)


def check_fig5_folder(out: Path, fig5_out: Path) -> None:
    """``--fig5-out`` is a folder with a calibration already or an experiment's report that
    shows one, and OUT holds filed checks to calibrate it from."""
    if not (out / "runs").is_dir():
        raise UserError(f"{out} holds no filed checks (no runs/): nothing to write to {fig5_out}")
    if (fig5_out / "critic_calibration.json").is_file():
        return
    from safeoc.experiments.engine import ExperimentError, load_experiment

    name = (
        read_summary(fig5_out).get("experiment") if (fig5_out / "summary.json").is_file() else None
    )
    try:
        shows = name is not None and "critic_calibration" in load_experiment(name).sections
    except ExperimentError:
        shows = False
    if not shows:
        raise UserError(
            f"--fig5-out {fig5_out} is not the folder of an experiment that shows the calibration"
        )


def read_summary(out: Path) -> dict:
    from safeoc.io import read_table

    try:
        return read_table(out / "summary.json")
    except ValueError as err:
        raise UserError(str(err)) from None


def tabular_stop(out: Path) -> str:
    from safeoc.checkpoint import load_arrays
    from safeoc.runs import RunFolder
    from safeoc.tabular.train import CHECKPOINT_KIND, TRAINER

    checkpoint = RunFolder(out).checkpoint_file(TRAINER)
    try:
        episode = int(load_arrays(checkpoint, CHECKPOINT_KIND, ("episode",))["episode"])
    except Exception:  # no checkpoint yet
        return f"{out} holds no checkpoint yet; start it again"
    return (
        f"{out} keeps its checkpoint at episode {episode}; "
        f"continue with: safeoc train tabular --out {out} --resume"
    )


def deep_stop(out: Path) -> str:
    from safeoc.deep.training import (
        BATCH_CHECKPOINT_FILE,
        BATCH_CHECKPOINT_KIND,
        BATCH_FILE,
        TRAINER,
        load_checkpoint,
    )
    from safeoc.runs import RunFolder

    try:
        if (out / BATCH_FILE).is_file():  # a seed batch: its seeds are at one update
            state = load_checkpoint(out / BATCH_CHECKPOINT_FILE, BATCH_CHECKPOINT_KIND)
            update = int(state["agents"][0]["update"])
        else:
            update = int(load_checkpoint(RunFolder(out).checkpoint_file(TRAINER))["update"])
    except Exception:  # no checkpoint yet
        return f"{out} holds no checkpoint yet; start it again"
    return (
        f"{out} keeps its checkpoint at update {update}; "
        f"continue with: safeoc train deep --out {out} --resume"
    )


class RenderKind(str, Enum):
    ansi = "ansi"
    png = "png"


def note(message: str) -> None:
    """A remark about the run (what was estimated or chosen for it), on stderr."""
    typer.echo(message, err=True)


@env_app.command("show")
def env_show(
    env: Annotated[str, typer.Option(help="Environment id.")] = "safeoc/FrozenFourRooms-v0",
    render: Annotated[RenderKind, typer.Option(help="Text grid or PNG figure.")] = RenderKind.ansi,
    out: Annotated[Path | None, typer.Option(help="Write to this file instead of stdout.")] = None,
) -> None:
    """Print the grid (or write a PNG of it with the frozen patch F and the goal G)."""
    from safeoc.envs import make_env
    from safeoc.envs.fourrooms import FourRoomsEnv, render_ansi

    base = make_env(env).unwrapped
    if not isinstance(base, FourRoomsEnv):
        raise UserError(f"env show draws grid worlds only; {env!r} is not one")
    if render is RenderKind.png:
        from safeoc.plotting.grid import save_environment_figure

        if out is not None and out.suffix.lower() != ".png":
            raise UserError(f"--out {out}: a PNG is written to a path ending in .png")

        path = save_environment_figure(
            out or Path("fig1_environment.png"), base.grid, base.goal_state, title=env
        )
        typer.echo(f"wrote {path}")
        return
    text = render_ansi(base.grid, base.goal_state)
    legend = (
        f"{env}: {len(base.grid.cells)} free states, goal G at cell "
        f"{base.grid.cells[base.goal_state]} (state {base.goal_state}), "
        f"{int(base.frozen_states.sum())} frozen cells F, # wall\n"
    )
    if out is None:
        typer.echo(text + legend, nl=False)
    else:
        from safeoc.io import write_text

        typer.echo(f"wrote {write_text(out, text)}")


class BootstrapKind(str, Enum):
    greedy = "greedy"
    expected = "expected"


Opt = typer.Option

# Flags shorter than their field's name (every other field is --field-name).
TABULAR_FLAGS = {"n_options": "--options"}
DEEP_FLAGS = {
    "n_options": "--options",
    "total_steps": "--steps",
    "n_epochs": "--epochs",
    "n_minibatches": "--minibatches",
    "learning_rate": "--lr",
}
TABULAR_OPTIONS = config_options(TabularRunConfig, TABULAR_FLAGS, skip=("soc",))
TABULAR_OPTIONS += config_options(SOCConfig, TABULAR_FLAGS)
DEEP_OPTIONS = config_options(PPOCConfig, DEEP_FLAGS)


def resumed_settings(
    settings: dict[str, Any], options: list[ConfigOption], keep: str, overwrite: bool
) -> Any:
    """On resume the saved config is kept: refuse ``--overwrite`` and every given setting but
    ``keep`` (returned, or None)."""
    if overwrite:
        raise UserError("--resume and --overwrite exclude each other")
    given = dict(settings)
    kept = given.pop(keep, None)
    if given:
        flags = sorted(o.flag for o in options if o.name in given)
        flag = next(o.flag for o in options if o.name == keep)
        dropped = ", ".join(flags)
        raise UserError(
            f"a resumed run keeps its saved config; drop {dropped} (only {flag} may change)"
        )
    return kept


@train_app.command("tabular")
@with_config_options(TABULAR_OPTIONS)
def train_tabular_cmd(
    out: Annotated[Path, Opt(help="Run folder.")],
    workers: Annotated[int | None, Opt(help="Threads [all cores].")] = None,
    resume: Annotated[bool, Opt(help="Continue the run in OUT.")] = False,
    overwrite: Annotated[bool, Opt(help="Replace the run in OUT.")] = False,
    progress: Annotated[bool, Opt(help="Show a progress bar.")] = True,
    settings: dict[str, Any] | None = None,
) -> None:
    """Train tabular Safe Option-Critic (Algorithm 1); psi = 0 is option-critic."""
    from safeoc.experiments.stats import sample_std
    from safeoc.tabular.soc import metric
    from safeoc.tabular.train import train_tabular

    settings = settings or {}
    if workers is not None and workers < 1:
        raise UserError(f"--workers must be >= 1, got {workers}")
    if resume:
        episodes = resumed_settings(settings, TABULAR_OPTIONS, "episodes", overwrite)
        with stopped_by_ctrl_c(lambda: tabular_stop(out)):
            state = train_tabular(
                out, resume=True, episodes=episodes, workers=workers, progress=progress, echo=note
            )
    else:
        cfg = TabularRunConfig.from_settings(settings)
        with stopped_by_ctrl_c(lambda: tabular_stop(out)):
            state = train_tabular(
                out, cfg, overwrite=overwrite, workers=workers, progress=progress, echo=note
            )
    last = metric(state.metrics[:, -min(100, state.episode) :], "return")
    typer.echo(
        f"{state.cfg.env} psi={state.cfg.soc.psi}: {state.cfg.trials} trials x "
        f"{state.episode} episodes; mean undiscounted return of the last {last.shape[1]} "
        f"episodes {last.mean():.2f} (sample std across trials "
        f"{sample_std(last.mean(axis=1)):.2f}); "
        f"run in {out}"
    )


@train_app.command("deep")
@with_config_options(DEEP_OPTIONS)
def train_deep_cmd(
    out: Annotated[Path, Opt(help="Run folder.")],
    resume: Annotated[bool, Opt(help="Continue the run in OUT.")] = False,
    overwrite: Annotated[bool, Opt(help="Replace the run in OUT.")] = False,
    max_updates: Annotated[
        int | None,
        Opt(help="Stop this call after that many updates, with a checkpoint (--resume goes on)."),
    ] = None,
    progress: Annotated[bool, Opt(help="Show a progress bar.")] = True,
    tensorboard: Annotated[bool, Opt(help="Write TensorBoard logs to OUT/tb.")] = True,
    seeds: Annotated[
        str | None,
        Opt(help="Train one agent per seed in one process (0-9, 0,3,7): runs OUT/seed_K."),
    ] = None,
    settings: dict[str, Any] | None = None,
) -> None:
    """Train Safe-PPOC (psi > 0), PPOC (psi = 0) or PPO (--options 1)."""
    settings = settings or {}
    if max_updates is not None and max_updates < 1:
        raise UserError(f"--max-updates must be >= 1, got {max_updates}")
    try:
        from safeoc.deep.training import BATCH_FILE, train_deep
    except ImportError as err:
        raise UserError(
            f"the deep trainer needs the 'deep' extra: pip install -e '.[deep]' ({err})"
        ) from None
    batch = seeds is not None or (resume and (out / BATCH_FILE).is_file())
    given: dict[str, Any] = {
        "progress": progress,
        "tensorboard": tensorboard,
        "max_updates": max_updates,
        "echo": note,
    }
    if resume:
        if seeds is not None:
            raise UserError("a resumed run keeps its seeds; drop --seeds")
        extend = resumed_settings(settings, DEEP_OPTIONS, "total_steps", overwrite)
        given |= {"resume": True, "total_steps": extend}
    else:
        if batch:  # the seeds are checked first, the settings then
            given["seeds"] = chosen_seeds(seeds or "", settings)
        given |= {"cfg": PPOCConfig(**settings), "overwrite": overwrite}
    with stopped_by_ctrl_c(lambda: deep_stop(out)):
        if batch:
            from safeoc.deep.training import read_batch, train_deep_seeds

            trained = train_deep_seeds(out, **given)
            folders = read_batch(out)[2]
            runs = list(zip(folders, trained.agents, strict=True))
        else:
            runs = [(out, train_deep(out, **given))]
    for folder, agent in runs:
        recent = agent.recent_returns
        mean = sum(recent) / len(recent) if recent else float("nan")
        typer.echo(
            f"{agent.cfg.env} psi={agent.cfg.psi} options={agent.cfg.n_options}: "
            f"{agent.global_step} steps; mean undiscounted return of the last {len(recent)} "
            f"episodes {mean:.1f}; run in {folder}"
        )


def chosen_seeds(text: str, settings: dict[str, Any]) -> tuple[int, ...]:
    """The seeds of ``--seeds`` (``seeds.parse_seeds``); ``--seed`` beside it is refused."""
    from safeoc.deep.seeds import parse_seeds

    if "seed" in settings:
        raise UserError("--seed and --seeds exclude each other")
    try:
        return parse_seeds(text)
    except ValueError as err:
        raise UserError(str(err)) from None


@bench_app.command("tabular")
def bench_tabular_cmd(
    trials: Annotated[int, Opt(help="Trials of the engine.")] = 50,
    episodes: Annotated[int, Opt(help="Episodes per trial of the engine.")] = 300,
    plain_seconds: Annotated[float, Opt(help="Seconds to time the plain loop.")] = 10.0,
    workers: Annotated[int | None, Opt(help="Engine threads [all cores].")] = None,
) -> None:
    """Agent steps per second: compiled engine vs the plain Python loop (last line JSON)."""
    from safeoc.experiments.bench import tabular_speed

    for flag, value in (("--trials", trials), ("--episodes", episodes), ("--workers", workers)):
        if value is not None and value < 1:
            raise UserError(f"{flag} must be >= 1, got {value}")
    if not plain_seconds > 0 or not math.isfinite(plain_seconds):
        raise UserError(f"--plain-seconds must be a positive number, got {plain_seconds}")

    tabular_speed(
        trials=trials,
        episodes=episodes,
        plain_seconds=plain_seconds,
        workers=workers,
        echo=typer.echo,
    )


@app.command("evaluate")
def evaluate_cmd(
    run: Annotated[Path, typer.Argument(help="Run folder of `safeoc train`.")],
    exact: Annotated[
        bool, Opt("--exact", help="Exact evaluation (deep runs: on an env with an exact model).")
    ] = False,
    monte_carlo: Annotated[
        int | None, Opt("--monte-carlo", help="Tabular: N roll-outs per start state.")
    ] = None,
    horizon: Annotated[int | None, Opt(help="Tabular roll-out horizon [time limit].")] = None,
    episodes: Annotated[int, Opt(help="Deep: episodes per mode.")] = 10,
    gif: Annotated[bool, Opt(help="Deep: also write a GIF where rendering works.")] = False,
    seed: Annotated[int, Opt(help="Seed of the roll-outs.")] = 0,
    out: Annotated[
        Path | None, Opt(help="Output folder of --exact/--monte-carlo [RUN/eval_*].")
    ] = None,
    from_tables: Annotated[
        bool,
        Opt(
            "--from-tables",
            help="Deep, with --exact: evaluate again the tables an earlier exact evaluation "
            "saved in the output folder (no checkpoint needed).",
        ),
    ] = False,
) -> None:
    """Evaluate a run: tabular runs exactly or by Monte Carlo, deep runs by roll-outs or exactly."""
    check_seed(seed)

    from safeoc.runs import RunFolder

    is_deep = RunFolder(run).trainer() == "deep"
    if from_tables and not (exact and is_deep):
        raise UserError("--from-tables goes with --exact on a deep run")
    if is_deep:
        if monte_carlo is not None:
            raise UserError("--monte-carlo is for tabular runs (deep runs: --episodes N)")
        if exact:
            from safeoc.experiments.evaluation import deep_exact_lines, evaluate_deep_exact

            check_out_folder(out, "exact.json", "an exact evaluation", run)

            try:
                with run_lock(run):
                    summary = evaluate_deep_exact(run, out, from_tables)
            except ValueError as err:
                raise UserError(str(err)) from None
            typer.echo("\n".join(deep_exact_lines(summary)))
            return
        if episodes < 1:
            raise UserError(f"--episodes must be >= 1, got {episodes}")
        from safeoc.deep.evaluate import evaluate_deep

        with run_lock(run):
            result = evaluate_deep(run, episodes=episodes, seed=10_000 + seed, gif=gif)
        for mode in ("deterministic", "stochastic"):
            r = result[mode]
            typer.echo(
                f"{mode:13s}: undiscounted return {r['mean_return']:.1f} +- "
                f"{r['std_return']:.1f} (sample std) over {episodes} episodes; steps per "
                f"option {r['option_share']}; first episode's option segments (option, steps) "
                f"{r['first_episode_option_segments'][:8]}"
            )
        if gif:
            typer.echo(f"gif: {result['gif']}")
        typer.echo(f"wrote {run}/eval/evaluation.json")
        return
    from safeoc.experiments.evaluation import evaluate_run, summary_table

    if exact == (monte_carlo is not None):
        raise UserError("give exactly one of --exact and --monte-carlo N")
    if monte_carlo is not None and monte_carlo < 2:
        raise UserError(f"--monte-carlo must be >= 2, got {monte_carlo}")
    if horizon is not None and horizon < 1:
        raise UserError(f"--horizon must be >= 1, got {horizon}")
    check_out_folder(out, "variance_map.json", "an evaluation", run)
    with run_lock(run):
        summary = evaluate_run(
            run,
            "exact" if exact else "monte-carlo",
            n_rollouts=monte_carlo or 100,
            seed=seed,
            horizon=horizon,
            out=out,
        )
    typer.echo(summary_table(summary))
    typer.echo(f"wrote {summary['folder']}/variance_map.npz, variance_map.json and heat maps")


@app.command("check-critic")
def check_critic_cmd(
    run: Annotated[Path, typer.Argument(help="Run folder of `safeoc train deep`.")],
    states: Annotated[int, Opt(help="States drawn from the agent's own episodes.")] = 30,
    rollouts: Annotated[int, Opt(help="Monte Carlo roll-outs from each state.")] = 50,
    seed: Annotated[int, Opt(help="Seed of the episodes, the draws and the roll-outs.")] = 0,
    horizon: Annotated[
        int | None, Opt(help="Roll-out length [the smallest H with gamma^H < 1e-4].")
    ] = None,
    out: Annotated[Path | None, Opt(help="Output folder [RUN/critic_check].")] = None,
    progress: Annotated[bool, Opt(help="Show a progress bar.")] = True,
) -> None:
    """Check a deep run's Q and variance critics against Monte Carlo roll-outs."""
    try:
        from safeoc.experiments.critic_check import check_critic, check_settings, summary_table
    except ImportError as err:
        raise UserError(
            f"check-critic needs the 'deep' extra: pip install -e '.[deep]' ({err})"
        ) from None
    check_settings(states, rollouts, horizon, prefix="--")
    check_seed(seed)
    check_out_folder(out, "critic_check.json", "a critic check", run)
    with stopped_by_ctrl_c(lambda: "stopped: nothing written"):
        result = check_critic(run, states, rollouts, seed, horizon, out, progress=progress)
    typer.echo(summary_table(result))
    typer.echo(f"wrote {result['folder']}/critic_check.json and calibration.png")


@theory_app.command("check")
def theory_check_cmd(
    partly: Annotated[int, Opt(help="Episodes of the partly trained policy.")] = 100,
    trained: Annotated[int, Opt(help="Episodes of the trained policy.")] = 2000,
    seed: Annotated[int, Opt(help="Seed of the training.")] = 0,
    out: Annotated[Path | None, Opt(help="Also write the tables as JSON here.")] = None,
) -> None:
    """Theorem 1 (which TD error makes the variance equation exact) and the gradient check."""
    from safeoc.experiments.theory import theory_check

    if not 1 <= partly < trained:
        raise UserError(f"need 1 <= --partly < --trained, got {partly} and {trained}")
    check_seed(seed)
    result = theory_check(partly=partly, trained=trained, seed=seed, echo=typer.echo)
    if out is not None:
        from safeoc.io import write_json

        typer.echo(f"wrote {write_json(out, result)}")


@reproduce_app.command("fourrooms")
def reproduce_fourrooms_cmd(
    out: Annotated[Path, Opt(help="Output folder (figures, report.md, summary.json).")],
    quick: Annotated[bool, Opt(help="Small preset for smoke tests and CI.")] = False,
    trials: Annotated[int | None, Opt(help="Trials per algorithm [50].")] = None,
    episodes: Annotated[int | None, Opt(help="Episodes per trial [5000].")] = None,
    psi: Annotated[float | None, Opt(help="psi of Safe OC [0.1].")] = None,
    seed: Annotated[int | None, Opt(help="Seed [0].")] = None,
    temperature: Annotated[
        float | None, Opt(help="Temperature; skips the sweep [chosen by the sweep].")
    ] = None,
    policies: Annotated[int | None, Opt(help="Policies evaluated for Fig. 4 [25].")] = None,
    rollouts: Annotated[int | None, Opt(help="Roll-outs per start state [100].")] = None,
    bootstrap: Annotated[BootstrapKind | None, Opt(help="Option bootstrap [greedy].")] = None,
    workers: Annotated[int | None, Opt(help="Threads [all cores].")] = None,
    overwrite: Annotated[bool, Opt(help="Replace an existing OUT.")] = False,
) -> None:
    """Figures 1-4 of the paper, a report and a summary, for option-critic and Safe OC."""
    check_seed(seed)
    from dataclasses import replace

    from safeoc.experiments.fourrooms import FourRoomsSettings, reproduce_fourrooms

    if workers is not None and workers < 1:
        raise UserError(f"--workers must be >= 1, got {workers}")
    base = FourRoomsSettings.quick() if quick else FourRoomsSettings()
    given = {
        "trials": trials,
        "episodes": episodes,
        "psi": psi,
        "seed": seed,
        "temperature": temperature,
        "eval_policies": policies,
        "rollouts": rollouts,
        "bootstrap": bootstrap.value if bootstrap else None,
        "workers": workers,
    }
    settings = replace(base, **{k: v for k, v in given.items() if v is not None})
    start = time.perf_counter()
    summary = reproduce_fourrooms(out, settings, overwrite=overwrite, echo=typer.echo)
    for c in summary["claims"].values():
        typer.echo(
            f"{'reproduced' if c['reproduced'] else 'NOT reproduced'}: {c['claim']} "
            f"(ratio {c['ratio_safe_over_oc']:.3g}, 95% CI [{c['ratio_ci95'][0]:.3g}, "
            f"{c['ratio_ci95'][1]:.3g}])"
        )
    typer.echo(
        f"wrote {out}/report.md, summary.json and 6 figures in {time.perf_counter() - start:.1f} s"
    )


class BackendKind(str, Enum):
    local = "local"
    ray = "ray"


@reproduce_app.command("critic-study")
def reproduce_critic_study_cmd(
    out: Annotated[Path, Opt(help="Output folder (filed checks, report.md, summary.json).")],
    runs: Annotated[
        Path | None,
        Opt(help="Run folders to check at their current checkpoints [none: report only]."),
    ] = None,
    states: Annotated[int, Opt(help="States per check.")] = 30,
    rollouts: Annotated[int, Opt(help="Monte Carlo roll-outs per state.")] = 50,
    seed: Annotated[int, Opt(help="Seed of the checks.")] = 0,
    report_only: Annotated[
        bool,
        Opt(
            help="Only rebuild the report from the checks in OUT (an experiment file's study: "
            "safeoc reproduce NAME --report-only)."
        ),
    ] = False,
    fig5_out: Annotated[
        Path | None,
        Opt(help="Write the Fig. 5 tasks' calibration from OUT's checks to this Fig. 5 folder."),
    ] = None,
) -> None:
    """Every variance head of some runs against the Monte Carlo oracle (a planned study that
    trains and checks its runs at given steps is an experiment file: safeoc reproduce
    critic_study)."""
    check_seed(seed)
    try:
        from safeoc.experiments.critic_check import check_settings
        from safeoc.experiments.critic_study import check_study, study_report
    except ImportError as err:
        raise UserError(f"needs the 'deep' extra: pip install -e '.[deep]' ({err})") from None
    writes_out = not (runs is None and fig5_out is not None and not report_only)
    if writes_out:
        check_out_folder(out, ("summary.json", "runs"), "a critic study")
        if any(out.glob("*_stage*.toml")) or (out / "provenance.json").is_file():
            raise UserError(f"{out} is an experiment's folder, not a critic study's")
        if (out / "summary.json").is_file() and not is_study_summary(read_summary(out)):
            raise UserError(
                f"{out} holds another report than a critic study's; choose another --out"
            )
        study = experiment_of_report(out)
        if study is not None:
            raise UserError(
                f"{out} holds the study of experiment {study}: "
                f"safeoc reproduce {study} --report-only rebuilds its report"
            )
    if not writes_out:
        summary = {"checks": []}  # only the calibration below
    elif report_only or runs is None:
        summary = study_report(out)
    else:
        check_settings(states, rollouts, None, prefix="--")
        if not runs.is_dir():
            raise UserError(f"--runs {runs} is not a folder")
        with stopped_by_ctrl_c(lambda: "stopped: the checks filed so far are kept"):
            summary = check_study(runs, out, states, rollouts, seed, echo=typer.echo)
    if summary["checks"] or runs is not None or report_only:
        typer.echo(f"{len(summary['checks'])} checks; wrote {out}/report.md and summary.json")
    if fig5_out is not None:
        from safeoc.experiments.critic_study import fig5_calibration

        check_fig5_folder(out, fig5_out)

        fig5_calibration(out, fig5_out)
        typer.echo(f"wrote {fig5_out}/critic_calibration.json")


def experiment_cmd(
    ctx: typer.Context,
    out: Annotated[
        Path | None,
        Opt(help="Output folder (runs/, stage files, figures, report.md) [results/NAME]."),
    ] = None,
    backend: Annotated[BackendKind, Opt(help="Where runs train.")] = BackendKind.local,
    workers: Annotated[int, Opt(help="Local backend: runs in parallel, one thread each.")] = 1,
    address: Annotated[str | None, Opt(help="Ray backend: HOST:PORT of the cluster.")] = None,
    report_only: Annotated[
        bool, Opt(help="Only rebuild the report and figures from the finished runs in OUT.")
    ] = False,
    status: Annotated[
        bool,
        Opt(
            "--status",
            help="Only say where a launch in OUT stands, per stage: its runs finished, under "
            "way (with their last logged step) and not started; nothing is trained or written.",
        ),
    ] = False,
) -> None:
    """Run an experiment file stage by stage (resumable), its checks, and its report."""
    from safeoc.experiments.engine import (
        ExperimentError,
        launch_status,
        load_experiment,
        reproduce,
    )

    name = ctx.info_name or ""
    if workers < 1:
        raise UserError(f"--workers must be at least 1, got {workers}")
    try:
        exp = load_experiment(name)
    except ExperimentError as err:
        also = " (and the commands fourrooms, critic-study)" if "known: " in str(err) else ""
        raise UserError(f"{err}{also}") from None
    if status and report_only:
        raise UserError("give one of --status and --report-only")
    try:
        folder = out if out is not None else Path("results") / exp.name
        if status:
            typer.echo("\n".join(launch_status(exp, folder)))
            return
        with stopped_by_ctrl_c(lambda: SWEEP_STOP):
            summary = reproduce(
                exp, folder, backend.value, workers, address, report_only, typer.echo
            )
    except ExperimentError as err:
        raise UserError(str(err)) from None
    if "runs_planned" not in summary:  # a critic study: its checks
        typer.echo(f"{len(summary['checks'])} checks; wrote {folder}/report.md and summary.json")
        return
    typer.echo(f"runs finished: {summary['runs_finished']} of {summary['runs_planned']}")
    if summary["psi_rule"]:
        for arm, rule in summary["psi_rule"]["arms"].items():
            typer.echo(f"psi* of {arm} = {rule['psi_star']}")
    for task, t in summary["tasks"].items():
        for pair, c in t["pairs"].items():
            for claim, v in c.get("verdicts", {"all claims": "unfinished"}).items():
                typer.echo(f"{task} {pair}: {claim}: {v}")
    typer.echo(f"wrote {folder}/report.md, summary.json and the figures")


def experiment_command(name: str) -> Any:
    """``experiment_cmd`` as a Click command for the experiment ``name``, its title as help."""
    single = typer.Typer(
        rich_markup_mode=None, add_completion=False, pretty_exceptions_enable=False
    )
    single.command()(experiment_cmd)
    command = typer.main.get_command(single)
    if name in shipped_experiments():
        command.help = f"{experiment_title(name)} (experiment file {name}.toml)."
        command.short_help = experiment_title(name)
    return command


@app.command("power")
def power_cmd(
    name: Annotated[str, typer.Argument(help="An experiment (a shipped name or a .toml file).")],
    out: Annotated[
        Path | None, Opt(help="The experiment's folder, with its summary.json [results/NAME].")
    ] = None,
    effect: Annotated[float, Opt(help="Relative change of the compared statistic.")] = 0.2,
    power: Annotated[float, Opt(help="Target power.")] = 0.8,
    max_seeds: Annotated[int, Opt(help="The most seeds per arm looked at.")] = 100,
    experiments: Annotated[int, Opt(help="Simulated experiments per seed count.")] = 500,
    resamples: Annotated[int, Opt(help="Bootstrap resamples of each interval.")] = 1000,
    seed: Annotated[int, Opt(help="Seed of the simulation.")] = 0,
) -> None:
    """Seeds per arm each undecided claim of an experiment needs (a power analysis on its
    committed runs): writes OUT/power.json and OUT/power.md."""
    check_seed(seed)
    from safeoc.experiments.engine import ExperimentError, load_experiment
    from safeoc.experiments.power import PowerSettings, power_analysis

    settings = PowerSettings(effect, power, max_seeds, experiments, resamples, seed)
    try:
        settings.check()
        exp = load_experiment(name)
        folder = out if out is not None else Path("results") / exp.name
        with stopped_by_ctrl_c(lambda: f"stopped: {folder}/power.md is left as it was"):
            power_analysis(exp, folder, settings, typer.echo)
    except (ExperimentError, ValueError) as err:
        raise UserError(str(err)) from None
    typer.echo(f"wrote {folder}/power.md and power.json")


@app.command("sweep")
def sweep_cmd(
    sweep_file: Annotated[Path, typer.Argument(help="Sweep file (TOML); see docs/sweeps.md.")],
    out: Annotated[Path | None, Opt(help="Sweep folder [runs/sweeps/NAME].")] = None,
    backend: Annotated[BackendKind, Opt(help="Where the runs execute.")] = BackendKind.local,
    workers: Annotated[int, Opt(help="Local processes (one thread each).")] = 1,
    address: Annotated[str | None, Opt(help="Ray cluster address HOST:PORT.")] = None,
    retries: Annotated[int, Opt(help="Ray: retries of a failed or lost run.")] = 3,
    status: Annotated[
        bool,
        Opt(help="Only say which runs are finished, under way (how far) or not started."),
    ] = False,
) -> None:
    """Run a grid of settings x seeds; finished runs are skipped, so it can be relaunched."""
    from safeoc.experiments.sweeps import run_sweep, status_lines, sweep_status

    if status:
        for line in status_lines(*sweep_status(sweep_file, out)):
            typer.echo(line)
        return
    with stopped_by_ctrl_c(lambda: SWEEP_STOP):
        outcome = run_sweep(
            sweep_file, out, backend.value, workers, address, retries, echo=typer.echo
        )
    typer.echo(
        f"{len(outcome.rows)} runs finished ({outcome.skipped} were already), "
        f"{len(outcome.failures)} failed"
    )
    for name, why in outcome.failures:
        typer.echo(f"  failed {name}: {why}")
    if outcome.failures:
        raise typer.Exit(1)


@app.command("aggregate")
def aggregate_cmd(
    sweep_dir: Annotated[Path, typer.Argument(help="Folder of a finished sweep.")],
) -> None:
    """Mean, 95% bootstrap interval and IQM over seeds of every metric, per setting."""
    from safeoc.experiments.sweeps import aggregate

    aggregate(sweep_dir)
    typer.echo((sweep_dir / "aggregate.md").read_text(), nl=False)
    typer.echo(f"wrote {sweep_dir}/aggregate.parquet and aggregate.md")


@plot_app.command("curves")
def plot_curves_cmd(
    sweep_dir: Annotated[Path, typer.Argument(help="Folder of a finished sweep.")],
) -> None:
    """Learning curves per setting with bootstrap bands (and a risk-return plot for four
    rooms)."""
    from safeoc.experiments.sweeps import plot_curves

    for path in plot_curves(sweep_dir):
        typer.echo(f"wrote {path}")


def given_value(message: str, argv: list[str]) -> str:
    """`` (got 'VALUE')`` for a parser's "Invalid value for '--FLAG'" that does not quote what
    was given on the command line; else nothing."""
    import re

    found = re.search(r"Invalid value for '(--[\w-]+)'", message)
    if not found:
        return ""
    flag = found.group(1)
    for k, arg in enumerate(argv):
        value = arg.partition("=")[2] if arg.startswith(flag + "=") else None
        if arg == flag and k + 1 < len(argv):
            value = argv[k + 1]
        if value is not None and repr(value) not in message:
            return f" (got {value!r})"
    return ""


def main(argv: list[str] | None = None) -> int:
    """Run the app; a bad value prints one line ``error: ...`` and returns 2."""
    try:
        # Outside standalone mode Click returns a command's ``typer.Exit`` code, not raises it.
        code = app(args=argv, prog_name="safeoc", standalone_mode=False)
    except typer.TyperException as err:  # usage errors from the command-line parser
        if type(err).__name__ == "NoArgsIsHelpError":  # a bare group: its help, not an error
            typer.echo(err.format_message())
            return 0
        message = err.format_message() + given_value(err.format_message(), argv or sys.argv[1:])
        typer.echo(f"error: {message}".replace("\n", " "), err=True)
        return err.exit_code
    except typer.Exit as ex:
        return int(ex.exit_code or 0)
    except typer.Abort:
        typer.echo("error: aborted", err=True)
        return 130
    except Interrupted as stop:
        typer.echo(f"interrupted: {stop}", err=True)
        return 130
    except Diverged as err:
        typer.echo(f"error: diverged: {err}", err=True)
        return 1
    except (UserError, ValueError) as err:
        typer.echo(f"error: {err}", err=True)
        return 2
    except ImportError as err:  # an optional dependency that is not installed
        missing = (err.name or "").split(".")[0]
        extra = OPTIONAL_EXTRAS.get(missing)
        hint = f": pip install -e '.[{extra}]'" if extra else ""
        typer.echo(f"error: {err}{hint}", err=True)
        return 2
    except MemoryError:
        typer.echo("error: out of memory; ask for fewer trials, options or roll-outs", err=True)
        return 2
    except OSError as err:  # a path that cannot be written, a full disk
        where = f" ({err.filename})" if err.filename else ""
        typer.echo(f"error: {err.strerror or err}{where}", err=True)
        return 2 if err.errno in BAD_PATH_ERRNOS else 1
    if code == 130:  # Typer's silent exit for a Ctrl-C outside a training loop
        typer.echo("interrupted", err=True)
    return code if isinstance(code, int) else 0


def run() -> None:
    """Console-script entry point. The current directory goes on the import path, as with
    ``python -m``, so that ``--env my_module:Id`` finds the user's module. After the command,
    its output is flushed and the exit handlers run, then the process ends without the
    interpreter's module-by-module teardown (about 1.2 s once PyTorch's compiled code is
    loaded; every file is closed by then)."""
    if "" not in sys.path and os.getcwd() not in sys.path:
        sys.path.insert(0, os.getcwd())
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    atexit._run_exitfuncs()
    os._exit(code)


if __name__ == "__main__":
    run()
