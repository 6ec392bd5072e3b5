"""surgkit data info / validate / split / merge."""
from __future__ import annotations

import sys
from pathlib import Path
from typing import List, Optional

import typer



def info_cmd(
    file: Path = typer.Argument(..., help="A surgkit HDF5 file."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON on stdout (for pipelines)."),
    json_out: Optional[Path] = typer.Option(None, "--json-out", help="Also write the JSON summary to this file."),
) -> None:
    """Print the tree, episodes, frames, durations, rates, label counts, stream ranges, cameras (kind, encoding,
    sizes, K) and splits."""
    from surgkit.data.info import info, render
    from surgkit.cli._common import write_json

    d = info(file)
    if json_out is not None:
        write_json(d, json_out)
    if as_json:
        write_json(d, None)
    else:
        render(d)


def upgrade_cmd(
    file: Path = typer.Argument(..., help="A surgkit HDF5 file of format version 1."),
    output: Path = typer.Option(..., "-o", "--output", help="The version-2 file to write."),
    force: bool = typer.Option(False, "--force", help="Overwrite the output if it exists."),
) -> None:
    """Convert a version-1 file to format version 2 (each padded frame's valid region stored as PNG, depth as 16-bit PNG)."""
    from surgkit.data.upgrade import upgrade_file

    r = upgrade_file(file, output, force=force)
    typer.echo(f"wrote {r['output']}: format version 2, {r['episodes']} episodes, {r['cameras']} cameras, "
               f"{r['images']} images ({r['input_bytes'] / 1e6:.1f} MB -> {r['output_bytes'] / 1e6:.1f} MB)")


def validate_cmd(
    file: Path = typer.Argument(..., help="A surgkit HDF5 file."),
    rate_tol: float = typer.Option(0.05, "--rate-tol",
                                   help="Allowed relative gap between the median time step and 1/rate_hz."),
    max_outliers: float = typer.Option(0.01, "--max-outliers",
                                       help="Allowed fraction of time steps more than half a period off nominal."),
    json_out: Optional[Path] = typer.Option(None, "--json-out", help="Also write the report as JSON to this file."),
) -> None:
    """Check a file against the format (version 2, or 1). Exit 0 when it passes, 1 with a report when a check fails, 2 if unreadable."""
    from surgkit.data.validate import validate_file
    from surgkit.cli._common import write_json

    rep = validate_file(file, rate_tol=rate_tol, max_outlier_frac=max_outliers)
    if json_out is not None:
        write_json(rep.to_dict(), json_out)
    if rep.ok:
        typer.echo(rep.format(max_lines=10) if rep.warnings else rep.summary())
        return
    typer.echo(rep.format())
    first = rep.problems[0]
    print(f"error: {file}: {first.field}: {len(rep.problems)} validation problem(s), first: {first}", file=sys.stderr)
    # typer.Exit is swallowed by run_cli's standalone_mode=False, so exit explicitly.
    raise SystemExit(1)


def split_cmd(
    file: Path = typer.Argument(..., help="A surgkit HDF5 file; the splits are written into it (atomically)."),
    by: str = typer.Option(..., "--by", help="user (whole users per split, plus LOUO folds), episode "
                                             "(stratified by user), random, or image (the images inside "
                                             "each image episode; written to image_mask/)."),
    ratios: str = typer.Option("0.7,0.2,0.1", "--ratios", help="train,valid,test (or train,test) ratios summing to 1."),
    seed: int = typer.Option(0, "--seed", help="Random seed; the same seed gives the same splits."),
    prefix: Optional[str] = typer.Option(None, "--prefix", help="Store splits as mask/<prefix>/train etc."),
    force: bool = typer.Option(False, "--force", help="Replace existing splits of the same names."),
) -> None:
    """Write named splits (train/valid/test) and, with --by user, leave-one-user-out folds into FILE."""
    from surgkit.data.splits import split_file

    splits = split_file(file, by=by, ratios=ratios, seed=seed, prefix=prefix, force=force)
    if by == "image":
        for name, per in splits.items():
            typer.echo(f"{name}: {sum(len(v) for v in per.values())} images in {len(per)} episode(s)")
        typer.echo(f"wrote {len(splits)} image splits into {file} (image_mask/)")
        return
    louo = [k for k in splits if "/louo/" in f"/{k}" and k.endswith("/test")]
    for name, ids in splits.items():
        if "/louo/" not in f"/{name}":
            typer.echo(f"{name}: {len(ids)} episodes: {', '.join(ids[:8])}{' …' if len(ids) > 8 else ''}")
    if louo:
        typer.echo(f"louo: {len(louo)} leave-one-user-out folds (use split names louo:<user> and louo:<user>/test)")
    typer.echo(f"wrote {len(splits)} splits into {file}")


def merge_cmd(
    inputs: List[Path] = typer.Argument(..., help="Surgkit HDF5 files to merge."),
    output: Path = typer.Option(..., "-o", "--output", help="The merged file to write."),
    force: bool = typer.Option(False, "--force", help="Overwrite the output if it exists."),
    on_clash: str = typer.Option("error", "--on-clash",
                                 help="What to do when an episode id is in several inputs: error, or prefix "
                                      "(rename to <file stem>_<id>)."),
) -> None:
    """Copy the episodes (and splits) of several files into one new file."""
    from surgkit.data.merge import merge_files

    res = merge_files(inputs, output, force=force, on_clash=on_clash)
    n_ren = sum(len(r) for r in res["renamed"].values())
    typer.echo(f"wrote {res['output']}: {res['episodes']} episodes from {len(inputs)} files"
               + (f", {n_ren} renamed" if n_ren else "") + f", {len(res['splits'])} splits")
    if res["partial_splits"]:
        print(f"note: splits {res['partial_splits'][:5]} exist in only some inputs; re-run `surgkit data split` "
              f"on {output} for splits over all episodes", file=sys.stderr)
