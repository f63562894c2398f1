"""``python -m yopo download``: fetch a dataset archive (resumable, SHA-256 verified) or extract one."""

from __future__ import annotations

import argparse

from ..data.download import archive_entry, check_sha256, extract, fetch, load_sources, pack_synthetic
from ..io import ConfigError

HELP = "Download a dataset archive (resume, SHA-256 check, atomic) or, with --extract, safely extract one."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--url", help="archive URL (http, https or file://)")
    parser.add_argument("--sha256", default=None,
                        help="expected SHA-256 (64 hex digits); 'null' or omitted: the sources entry's, else not verified")
    parser.add_argument("--sources", help="sources YAML (workflow/sources.yaml or a synthetic pack manifest)")
    parser.add_argument("--dataset", help="dataset key in --sources (e.g. nocs, housecat6d, synthetic_real)")
    parser.add_argument("--archive", help="archive name in --sources (e.g. real_test.zip)")
    parser.add_argument("--out", help="where the downloaded archive goes (data/raw/<dataset>/<archive>); an existing "
                        "file there is verified against the SHA-256 and kept if it matches, without a download")
    parser.add_argument("--retries", type=int, default=3, help="resume attempts after an interrupted transfer")
    parser.add_argument("--timeout", type=float, default=60.0, help="socket timeout in seconds")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--extract", metavar="ARCHIVE", help="extract ARCHIVE instead of downloading")
    parser.add_argument("--dest", help="extraction root (data/<dataset>)")
    parser.add_argument("--subdir", default="", help="folder under --dest for the content (default: sources' 'dest')")
    parser.add_argument("--no-strip", action="store_true", help="keep a single top-level folder of the archive")
    parser.add_argument("--marker", help="JSON written after a complete extraction")
    parser.add_argument("--pack", nargs="+", metavar="SRC",
                        help="pack generated synthetic trees into official-style zips + manifest.yaml (file:// URLs)")
    parser.add_argument("--flavour", choices=("real", "camera"), help="synthetic flavour for --pack")


def run(args: argparse.Namespace) -> int:
    from . import check_min

    check_min(args.retries, "--retries", 0)
    check_min(args.timeout, "--timeout", 0, strict=True)  # 0 makes the socket non-blocking: a cryptic EINPROGRESS
    if args.pack:
        if not (args.flavour and args.out):
            raise ConfigError("--pack needs --flavour and --out (the folder for the archives and manifest.yaml)")
        print(f"wrote {pack_synthetic(args.pack, args.flavour, args.out)}")
        return 0
    entry = {}
    if args.sources:
        if not (args.dataset and args.archive):
            raise ConfigError("--sources needs --dataset and --archive")
        # extraction needs no URL: the HouseCat6D archives (url: null) are placed by hand
        entry = archive_entry(load_sources(args.sources), args.dataset, args.archive, args.sources,
                              need_url=not args.extract)
    if args.extract:
        if not args.dest:
            raise ConfigError("--extract needs --dest")
        subdir = args.subdir or entry.get("dest", "")
        strip = not args.no_strip and entry.get("strip", True)
        info = extract(args.extract, args.dest, subdir, strip=bool(strip), marker=args.marker)
        print(f"{args.extract}: {info['files']} files extracted into {info['dest']}")
        return 0
    url = args.url or entry.get("url")
    given = args.sha256 not in (None, "", "null", "None")
    sha = check_sha256(args.sha256, "--sha256") if given else entry.get("sha256")
    if not url or not args.out:
        raise ConfigError("download needs --url (or --sources/--dataset/--archive) and --out")
    fetch(url, args.out, sha, retries=args.retries, timeout=args.timeout, progress=not args.no_progress)
    return 0
