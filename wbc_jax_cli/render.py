"""``wbc-jax render RUN_DIR``: the filmstrip PNG and GIF of a saved rollout (:mod:`wbc_jax.render`)."""

from __future__ import annotations

from pathlib import Path

from wbc_jax_cli.common import EXIT_ENV, EXIT_INPUT, EXIT_OK, CliError, epilog, out_dir, positive


def _render(args, argv):
    from wbc_jax.render import RenderError, load_rollout, render_rollout

    positive(args, "frames", "width", "height")
    positive(args, "gif_frames", allow_zero=("gif_frames",))
    run_dir = Path(args.run_dir)
    try:
        load_rollout(run_dir)
    except RenderError as e:
        raise CliError(str(e), EXIT_INPUT) from e
    out_dir(run_dir)
    try:
        res = render_rollout(run_dir, frames=args.frames, gif_frames=args.gif_frames, width=args.width,
                             height=args.height)
    except RenderError as e:
        raise CliError(str(e), EXIT_ENV) from e
    print(f"wrote {res['filmstrip']}" + (f" and {res['gif']}" if res["gif"] else "") + f" (OpenGL: {res['backend']})")
    return EXIT_OK


def register(sub):
    """Add ``render`` to the subcommands ``sub`` of ``wbc-jax``."""
    p = sub.add_parser("render", help="filmstrip PNG and GIF of a saved rollout",
                       description="Render a saved rollout (a run folder of run double-support / four-contacts): "
                                   "a filmstrip PNG and a GIF with the contact forces and CoPs drawn; headless "
                                   "(EGL, else OSMesa; MUJOCO_GL to choose).",
                       epilog=epilog("wbc-jax render results/four_contacts --frames 6",
                                     "Writes RUN_DIR/filmstrip.png and RUN_DIR/rollout.gif."))
    p.add_argument("run_dir", help="run folder holding scene.mjb and logs.npz")
    p.add_argument("--frames", type=int, default=6, help="frames of the filmstrip (default 6)")
    p.add_argument("--gif-frames", type=int, default=60, help="frames of the GIF (0: no GIF; default 60)")
    p.add_argument("--width", type=int, default=360,
                   help="width in pixels of each filmstrip panel and GIF frame (default 360)")
    p.add_argument("--height", type=int, default=480,
                   help="height in pixels of each filmstrip panel and GIF frame (default 480)")
    p.set_defaults(func=_render)
