"""The command line: ``coherent-lightcuts render|maps|info|convert|bench``.

Errors in the input print one line on stderr and exit with status 2; an interrupted
render exits with 130 and leaves existing output files untouched.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import warnings
from pathlib import Path

from .atomic import check_writable
from .errors import RenderError, SceneError


PROG = "coherent-lightcuts"
#: ``bench`` names and the scripts of the repository's ``benchmarks/`` folder they run.
BENCHMARKS = {"table1": "paper_tables.py", "table2": "paper_tables.py", "tradeoff": "tradeoff.py",
              "scaling": "scaling.py", "convergence": "vpl_convergence.py", "peer": "peer.py",
              "distributed": "distributed.py", "floor": "floor.py", "overhead": "overhead.py",
              "cubemaps": "cubemaps.py", "ray-order": "ray_order.py", "examples": "readme_examples.py"}
#: Scripts that plot (matplotlib: the ``notebooks`` extra).
PLOTTING = {"tradeoff.py", "scaling.py", "vpl_convergence.py", "peer.py"}


SCENE_HELP = "a scene file (.toml, or Mitsuba 3 .xml) or a built-in name, e.g. cornell"


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line on stderr, like every other error (status 2)."""

    def error(self, message: str):
        self.exit(2, f"{PROG}: error: {message} (see `{self.prog} --help`)\n")

    def parse_args(self, args=None, namespace=None):
        """As argparse's, but an option no command knows (``render --widht``) points to that
        command's help, where argparse's top-level parser would point to its own."""
        argv = sys.argv[1:] if args is None else list(args)
        parsed, extra = self.parse_known_args(argv, namespace)
        if extra:
            command = getattr(parsed, "command", None)
            after = command in argv and extra[0] in argv[argv.index(command) + 1:]  # (one of the command's)
            where = f"{self.prog} {command}" if after else self.prog
            self.exit(2, f"{PROG}: error: unrecognized arguments: {' '.join(extra)} (see `{where} --help`)\n")
        return parsed


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG,
                                description="Many-light rendering: brute force, Lightcuts, Coherent Lightcuts.")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("render", help="render a scene file or built-in scene to EXR")
    _render_options(r, method=True)
    r.add_argument("--out", required=True, help="output EXR file (linear RGB, float32)")
    r.add_argument("--png", help="also write an sRGB PNG preview")
    r.add_argument("--exposure", type=float, help="PNG exposure in stops (default: automatic)")
    r.add_argument("--stats", help="also write the statistics as JSON")
    r.add_argument("--verify", type=int, default=0, metavar="N",
                   help="measure the error at N pixels against brute force (stats 'verify'; default off)")
    r.add_argument("--quiet", action="store_true", help="no progress bar")

    m = sub.add_parser("maps", help="coherent-region maps (Fig. 1, Fig. 3) and Table II as PNG, JSON and markdown")
    _render_options(m, method=False)
    m.add_argument("--out", required=True, help="output folder (created if missing)")
    m.add_argument("--quiet", action="store_true", help="no progress bar")

    b = sub.add_parser("bench", usage=f"{PROG} bench NAME [--out DIR] [--quick] [--quiet] [-- SCRIPT_OPTIONS]",
                       help="run a benchmark of the repository's benchmarks/ folder",
                       description="Run one of the repository's benchmark scripts (benchmarks/*.py) in this "
                                   "process. table1 and table2 both run paper_tables.py, which writes both tables.",
                       epilog="Options after -- go to the script itself, e.g. "
                              "`coherent-lightcuts bench tradeoff --quick -- --scenes cornell-direct`.")
    b.add_argument("name", choices=list(BENCHMARKS), help="which benchmark (" + ", ".join(
        f"{k}: {v}" for k, v in BENCHMARKS.items()) + ")")
    b.add_argument("--out", help="results folder (default: the repository's benchmarks/results; with --quick a "
                   "new temporary folder)")
    b.add_argument("--quick", action="store_true", help="a tiny run (seconds to a minute)")
    b.add_argument("--quiet", action="store_true", help="no progress bar")

    i = sub.add_parser("info", help="polygons, VPLs per kind and materials of a scene")
    i.add_argument("scene", help=SCENE_HELP)
    _scene_options(i)
    i.add_argument("--json", action="store_true", help="print JSON")

    c = sub.add_parser("convert", help="write a scene (a Mitsuba 3 .xml, say) as this project's TOML scene file")
    c.add_argument("scene", help=SCENE_HELP)
    c.add_argument("out", help="the .toml file to write (its mesh files named relative to its folder where they "
                               "lie under it, else by absolute path)")
    _scene_options(c)
    return p


def _scene_options(p: argparse.ArgumentParser) -> None:
    """How a scene is loaded (``load_scene``'s arguments)."""
    p.add_argument("--data-dir", help="folder of external scene data (data: paths)")
    p.add_argument("--no-cache", action="store_true", help="parse mesh files even if the mesh cache holds them")
    p.add_argument("-D", dest="defines", action="append", default=[], metavar="NAME=VALUE",
                   help="Mitsuba scenes: set the parameter $NAME (overrides its <default>); repeatable")
    p.add_argument("--area-vpls", type=int, help="Mitsuba scenes: VPLs of all area lights together (default 1000)")
    p.add_argument("--envmap-vpls", type=int, help="Mitsuba scenes: VPLs of each environment map (default 4000)")
    p.add_argument("--indirect-vpls", type=int,
                   help="Mitsuba scenes: indirect VPLs by particle tracing (default 0: direct light only)")


def _load(args):
    from .scene import load_scene

    defines = {}
    for item in args.defines:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise ValueError(f"-D {item}: expected NAME=VALUE")
        defines[name] = value
    if args.data_dir is not None and not Path(args.data_dir).is_dir():  # (else unused, without a word)
        raise ValueError(f"--data-dir {args.data_dir}: " + ("not a folder" if Path(args.data_dir).exists() else "no such folder"))
    return load_scene(args.scene, data_dir=args.data_dir, cache=not args.no_cache, defines=defines or None,
                      area_vpls=args.area_vpls, envmap_vpls=args.envmap_vpls, indirect_vpls=args.indirect_vpls)


def _render_options(p: argparse.ArgumentParser, method: bool) -> None:
    p.add_argument("scene", help=SCENE_HELP)
    if method:
        p.add_argument("--method", choices=["brute", "lightcuts", "coherent"],
                       help="default: the scene's [render] method")
    p.add_argument("--error", type=float, help="relative error threshold a (0.02 = 2%%)")
    p.add_argument("--max-cut", type=int, help="maximum cut size (default 1000)")
    p.add_argument("--block", type=int, help="initial block side in pixels (coherent; default 16)")
    p.add_argument("--min-block", type=int,
                   help="narrowest block side a split makes, in pixels; narrower blocks hand off to per-pixel "
                        "Lightcuts (coherent; default 4, the paper's 2)")
    p.add_argument("--width", type=int,
                   help="image width in pixels (default: the scene's; given alone, the height keeps its aspect)")
    p.add_argument("--height", type=int,
                   help="image height in pixels (default: the scene's; given alone, the width keeps its aspect)")
    p.add_argument("--seed", type=int, help="seed of VPL generation and light trees")
    p.add_argument("--workers", type=int, help="threads rendering tiles (default: every core)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="render the tiles on the Dask cluster of this scheduler, e.g. tcp://10.0.0.5:8786 "
                        "(the `distributed` extra; not with --workers)")
    _scene_options(p)


def _maps(args) -> None:
    from . import film
    from .coherence import region_colours, table2_markdown
    from .render import render

    _check_options(args)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"--out {out} is a file: maps writes a folder of files")
    scene = _load(args)
    out.mkdir(parents=True, exist_ok=True)  # after the scene (a bad one leaves no folder), before the render
    check_writable(out / "image.png")
    with _executor(args) as executor:
        result = render(scene, method="coherent", error=args.error, max_cut=args.max_cut, block=args.block,
                        min_block=args.min_block, seed=args.seed, width=args.width, height=args.height,
                        workers=args.workers, executor=executor, optimal=True, progress=not args.quiet)
    film.write_png(out / "image.png", result.image)
    # The maps as they are on the display: region colours, and grey levels for the share (0-1)
    # and the cut (white: the largest cut).
    film.write_display_png(out / "fig1_regions.png", region_colours(result.maps["fig1_regions"]))
    film.write_display_png(out / "fig3_share.png", result.maps["fig3_share"][..., None].repeat(3, axis=2))
    cut = result.maps["cut_size"].astype("float64")
    white = max(float(cut.max()), 1.0)
    film.write_display_png(out / "cut_size.png", (cut / white)[..., None].repeat(3, axis=2))
    film.write_stats(out / "stats.json", result.stats)
    film.write_text(out / "table2.md", table2_markdown(scene.name, result.stats) + "\n")
    print(f"{out}: image.png fig1_regions.png fig3_share.png cut_size.png (white: a cut of {white:.0f}) "
          f"stats.json table2.md")
    print(table2_markdown(scene.name, result.stats))


def _render(args) -> None:
    from . import film
    from .render import render

    _check_options(args)
    if args.exposure is not None:
        film.check_exposure(args.exposure, "--exposure")
        if args.png is None:
            raise ValueError("--exposure sets the PNG preview's exposure: it needs --png (the EXR is linear)")
    _check_outputs(args)
    scene = _load(args)
    with _executor(args) as executor:
        result = render(scene, method=args.method, error=args.error, max_cut=args.max_cut, block=args.block,
                        min_block=args.min_block, seed=args.seed, width=args.width, height=args.height,
                        workers=args.workers, executor=executor, progress=not args.quiet, verify=args.verify)
    film.write_exr(args.out, result.image)
    exposure = args.exposure
    if args.png:
        exposure = film.auto_exposure(result.image) if exposure is None else exposure
        film.write_png(args.png, result.image, exposure)
    if args.stats:
        film.write_stats(args.stats, result.stats)
    print(f"{args.out}: {result.summary()}")
    if args.png and args.exposure is None:  # (per image: two renders' PNGs compare at one --exposure)
        print(f"{args.png}: sRGB preview at {exposure:+.2f} stops, automatic (--exposure sets it)")
    if "verify" in result.stats:
        from .verify import summary_line

        print(summary_line(result.stats["verify"]))


def _check_outputs(args) -> None:
    """render's output files: each its own, named for its format, and writable (checked
    before a long render)."""
    from . import film

    outputs = [(option, path, suffix) for option, path, suffix in
               (("--out", args.out, ".exr"), ("--png", args.png, ".png"), ("--stats", args.stats, ".json"))
               if path is not None]
    named = {}
    for option, path, _ in outputs:  # a later file would silently replace an earlier one
        other = named.setdefault(Path(path).resolve(), option)
        if other != option:
            raise ValueError(f"{other} and {option} both name {path}: each output needs its own file")
    for option, path, suffix in outputs:
        film.check_suffix(path, suffix, option)
        try:
            check_writable(path)  # a missing or read-only folder, found now rather than after the render
        except OSError as e:  # its message names the path; the option leads it
            raise type(e)(f"{option} {e.strerror or e}") from None


def _check_options(args) -> None:
    """The render's options, before the scene loads (and before maps makes its folder):
    --workers and --scheduler exclude each other, and the numbers obey render()'s rules."""
    from .scene import check_render_settings

    if args.scheduler is not None and args.workers is not None:
        raise ValueError("pass --workers or --scheduler, not both: the cluster's workers render the tiles")
    names = ("error", "max_cut", "block", "min_block", "seed", "width", "height", "workers", "indirect_vpls", "verify")
    check_render_settings(**{name: getattr(args, name, None) for name in names})
    if args.error is not None and args.error >= 1:  # (legal, but rarely what "--error 2" meant)
        print(f"{PROG}: warning: --error {args.error:g} is a = {100 * args.error:g}%: the threshold is a fraction "
              f"of each pixel's estimate (0.02 = 2%)", file=sys.stderr)


@contextlib.contextmanager
def _executor(args):
    """None (threads of this process), or a Dask client of ``--scheduler`` (closed after)."""
    if args.scheduler is None:
        yield None
        return
    from .cluster import connect

    client = connect(args.scheduler)
    try:
        yield client
    finally:
        client.close()


def benchmarks_dir() -> Path:
    """The repository's ``benchmarks/`` folder.

    The scripts are not part of the installed package (they are the repository's
    measurements, with their results beside them), so they are looked for in the source
    checkout the package runs from (``src/coherent_lightcuts/../../benchmarks``: an editable
    install or ``PYTHONPATH=src``), then in the current directory and its parents (a
    checkout with the package installed from it). They import nothing relative to their own
    location, so ``runpy`` can run them from wherever they are found.
    """
    wanted = sorted(set(BENCHMARKS.values()))
    here = Path.cwd().resolve()
    candidates = [Path(__file__).resolve().parents[2] / "benchmarks",
                  *(d / "benchmarks" for d in (here, *here.parents))]
    for folder in candidates:
        if all((folder / name).is_file() for name in wanted):
            return folder
    raise FileNotFoundError(
        f"`{PROG} bench` runs the repository's benchmark scripts (benchmarks/{', '.join(wanted)}), which are "
        f"not installed with the package: none found beside the package ({candidates[0]}) nor in "
        f"{here} or its parents; run it from a checkout of the repository")


def _bench(args) -> None:
    import importlib.util
    import runpy

    script = benchmarks_dir() / BENCHMARKS[args.name]
    if script.name in PLOTTING and importlib.util.find_spec("matplotlib") is None:
        raise FileNotFoundError(f"{script.name} plots with matplotlib, which is not installed: "
                                f"pip install \"coherent_lightcuts[notebooks]\" (or matplotlib)")
    if script.name == "distributed.py" and importlib.util.find_spec("distributed") is None:
        raise FileNotFoundError(f"{script.name} runs a Dask cluster, and Dask's distributed is not installed: "
                                f"pip install \"coherent_lightcuts[distributed]\"")
    argv = [str(script), *(["--out", args.out] if args.out else []), *(["--quick"] if args.quick else []),
            *(["--quiet"] if args.quiet else []), *args.script_args]
    saved = sys.argv
    sys.argv = argv
    try:
        runpy.run_path(str(script), run_name="__main__")
    except AssertionError as e:  # a benchmark's check of its result against the reference
        raise RenderError(f"{script.name}: check failed, nothing reported: {e}") from e
    finally:
        sys.argv = saved


def _vpl_counts(vpls: dict) -> str:
    """``21,000: oriented 21,000 of which 20,000 indirect``: the indirect VPLs are among the
    oriented ones, not more of them."""
    kinds = {k: v for k, v in vpls.items() if k != "indirect"}
    parts = [f"{k} {v:,}" + (f" of which {vpls['indirect']:,} indirect" if k == "oriented" and vpls.get("indirect") else "")
             for k, v in kinds.items() if v]
    return f"{sum(kinds.values()):,}: {', '.join(parts)}"


def _info(args) -> None:

    info = _load(args).info()
    if args.json:
        print(json.dumps(info, indent=2))
        return
    print(f"{info['name']}: {info['polygons']:,} polygons, {info['resolution'][0]}x{info['resolution'][1]}")
    print(f"VPLs: {_vpl_counts(info['vpls'])}")
    print("materials:")
    for name, m in info["materials"].items():
        gloss = f", specular {m['specular']}, exponent {m['exponent']:g}" if any(m["specular"]) else ""
        print(f"  {name}: diffuse {m['diffuse']}{gloss}")


def _convert(args) -> None:
    if not args.out.lower().endswith(".toml"):
        raise ValueError(f"the output must be a .toml file, got {args.out!r}")
    scene = _load(args)
    scene.to_toml(args.out)
    print(f"{args.out}: {scene.name}, {scene.polygons:,} polygons, {len(scene.materials)} materials, "
          f"{len(scene.point_lights) + len(scene.directional_lights) + len(scene.area_lights) + len(scene.envmaps)} lights")


def _show_warning(message, category, filename, lineno, file=None, line=None):
    """The package's warnings (SceneWarning, CacheWarning, ...: each names its own file, line or
    folder) on one line each; another library's as Python shows them."""
    if category.__module__.partition(".")[0] == __package__:
        print(f"{PROG}: warning: {message}", file=sys.stderr)
    else:
        sys.stderr.write(warnings.formatwarning(message, category, filename, lineno, line))


def _silence_stdout() -> None:
    """Points stdout at /dev/null: what is still buffered must not fail again at exit."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    os.close(devnull)


def _as_option(error: Exception, args) -> str:
    """A setting's error as its option gave it: ``width must be ...`` (render()'s and
    load_scene()'s words) becomes ``--width 0: width must be ...`` where --width was given."""
    message = str(error)
    name = message.split(" ", 1)[0]
    value = getattr(args, name, None) if type(error) is ValueError and name.isidentifier() else None
    if value is None or isinstance(value, (bool, list)) or not message.startswith(f"{name} must "):
        return message
    return f"--{name.replace('_', '-')} {value}: {message}"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    script_args: list[str] = []
    if "--" in argv and "bench" in argv[:argv.index("--")]:  # bench ... -- options of the script
        k = argv.index("--")
        argv, script_args = argv[:k], argv[k + 1:]
    args = _parser().parse_args(argv)
    args.script_args = script_args
    warnings.showwarning = _show_warning
    try:
        {"render": _render, "maps": _maps, "info": _info, "bench": _bench, "convert": _convert}[args.command](args)
        sys.stdout.flush()  # a closed pipe shows here, not as a traceback at exit
    except BrokenPipeError:  # stdout closed early (`| head`): quiet, as cat or grep
        _silence_stdout()
        return 141  # what the shell reports for a program killed by SIGPIPE (128 + 13)
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; no output was changed", file=sys.stderr)
        return 130
    except (SceneError, ValueError, FileNotFoundError, NotImplementedError, RenderError, OSError) as e:
        print(f"{PROG}: error: {_as_option(e, args)}", file=sys.stderr)
        return 2
    except MemoryError as e:  # too large a render or too many VPLs for this machine
        print(f"{PROG}: error: out of memory: {e or 'ask for fewer pixels or VPLs'}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
