"""The ``safeoc`` command: thin wrappers that delegate to the library."""

from __future__ import annotations

import sys
from enum import Enum
from pathlib import Path
from typing import Annotated

import gymnasium as gym
import typer

import safeoc  # noqa: F401  (registers the environments)

app = typer.Typer(
    help="safeoc: Safe Option-Critic with a Bellman-style variance of return.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
env_app = typer.Typer(help="Inspect the environments.", no_args_is_help=True)
app.add_typer(env_app, name="env")


class UserError(Exception):
    """A bad value from the user: reported as one line, exit status 2."""


class RenderKind(str, Enum):
    ansi = "ansi"
    png = "png"


def make_env(env_id: str, **kwargs: object) -> gym.Env:
    """``gymnasium.make`` with a one-line error for an unknown id."""
    try:
        return gym.make(env_id, **kwargs)
    except gym.error.Error as err:
        raise UserError(f"unknown environment {env_id!r} ({err})") from None


@env_app.command("show")
def env_show(
    env: Annotated[str, typer.Option(help="Environment id.")] = "safeoc/FrozenFourRooms-v0",
    render: Annotated[RenderKind, typer.Option(help="Text grid or PNG figure.")] = RenderKind.ansi,
    out: Annotated[Path | None, typer.Option(help="Write to this file instead of stdout.")] = None,
) -> None:
    """Print the grid (or write a PNG of it with the frozen patch F and the goal G)."""
    from safeoc.envs.fourrooms import FourRoomsEnv, render_ansi

    base = make_env(env).unwrapped
    if not isinstance(base, FourRoomsEnv):
        raise UserError(f"env show draws grid worlds only; {env!r} is not one")
    if render is RenderKind.png:
        from safeoc.plotting.grid import save_environment_figure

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


def main(argv: list[str] | None = None) -> int:
    """Run the app; a bad value prints one line ``error: ...`` and returns 2."""
    try:
        app(args=argv, prog_name="safeoc")
    except SystemExit as ex:
        return ex.code if isinstance(ex.code, int) else (0 if ex.code is None else 1)
    except (UserError, ValueError) as err:
        typer.echo(f"error: {err}", err=True)
        return 2
    return 0


def run() -> None:
    """Console-script entry point."""
    sys.exit(main())


if __name__ == "__main__":
    run()
