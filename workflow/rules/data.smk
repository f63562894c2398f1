# Data: download -> extract -> convert, for every dataset; the synthetic sets go through the same chain.
#
#   snakemake results/index/real275_test -j2          REAL275 test index (downloads what it needs)
#   snakemake data_nocs -j2                           all four NOCS indices (camera25/real275 x train/test)
#   snakemake data_housecat6d -j2                     HouseCat6D (archives placed by hand, see sources.yaml)
#   snakemake data_synthetic -j2                      synthetic REAL-like + CAMERA-like indices, offline
#
# Paths:
#   data/raw/<group>/<archive>                 downloaded archives (resumable, SHA-256 verified, atomic)
#   data/<group>/...                           extracted content; data/<group>/.extracted/<archive>.json
#                                              marks a completed extraction (written last)
#   results/index/<dataset>_<split>/           annotation index folders (meta.json, images.jsonl,
#                                              arrays.npz, report.json: kept/dropped counts and reasons)
# <group> is the archive source of workflow/sources.yaml: `nocs` (shared by real275 and camera25,
# like SPD's data/ folder), `housecat6d`, or `synthetic_real` / `synthetic_camera`.
#
# Synthetic chain (runs in CI, no network): `yopo synth` writes each split under
# data/synthetic_src/<flavour>_<split>/, `yopo download --pack` packs them into official-style zips
# (real_train.zip, obj_models.zip, deformnet_eval.zip, ...) plus a manifest with file:// URLs and
# SHA-256 in data/synthetic_remote/<flavour>/, and the very same download/extract/prepare rules as
# for the official data take it from there. (tests/data/test_download.py covers the same download
# code against an HTTP server on 127.0.0.1: resume after truncation, corrupted transfer refetched.)
#
# DVC: the raw archives are tracked with `dvc add data/raw/nocs data/raw/housecat6d` (one .dvc file
# per group, pushed to the DVC remote, so a collaborator runs `dvc pull` instead of the download; the
# download rule then finds verified files and does nothing). The prepared indices are *outputs* of the
# coarse DVC stage that runs `snakemake data_nocs` / `data_housecat6d` / `data_synthetic` (outs:
# results/index/<name>, cached; deps: yopo/data, workflow/rules/data.smk, workflow/sources.yaml;
# params: data.prepare, data.synthetic). Extracted data under data/<group>/ is neither: it is
# rebuilt from the archives. The synthetic archives are not tracked (regenerated in seconds).
#
# Official data (same rules; the archives come from workflow/sources.yaml; sha256 there are null =
# unknown, so downloads are only checked for size and zip/tar signature until you fill them in;
# editing sources.yaml re-runs no job, see data_download). Expected counts, from the
# NOCS paper and SPD's pose_data.py statistics (not re-measured here, no access to the data):
#   real275_test    2754 images (SPD log "Total images: 2754"); SPD drops 2 instances (< 64 depth px)
#   real275_train   ~4.3K frames found in 7 scenes (paper)
#   camera25_test   25,000 frames listed; SPD drops 3792 (missing files) + 132 (box > 600x440) +
#                   1856 (no foreground) images and 50 instances -> 19,220 images kept with
#                   broken_camera_val_mesh=spd; dmsr also drops the images holding bottle d3b53f56...
#   camera25_train  ~275K frames found (paper); drops as above plus failed alignments
# report.json next to each index gives the measured numbers and reasons; compare them with these.
import yaml

DATA_SOURCES = yaml.safe_load(open("workflow/sources.yaml"))

# Which archives (of which group) each index needs, and the extracted root it is converted from.
NOCS_NEEDS = {
    ("real275", "train"): ["real_train.zip", "obj_models.zip"],
    ("real275", "test"): ["real_test.zip", "obj_models.zip", "deformnet_eval.zip"],
    ("camera25", "train"): ["camera_train.zip", "obj_models.zip"],
    ("camera25", "test"): ["camera_val25K.zip", "obj_models.zip", "deformnet_eval.zip"],
}
INDEX_SOURCES = {}
for (_ds, _split), _archives in NOCS_NEEDS.items():
    INDEX_SOURCES[f"{_ds}_{_split}"] = ("nocs", _archives)
    _fl = "real" if _ds == "real275" else "camera"
    INDEX_SOURCES[f"synthetic_{_fl}_{_split}"] = (f"synthetic_{_fl}", _archives)
_HC_ARCHIVES = sorted(DATA_SOURCES["housecat6d"]["archives"])
INDEX_SOURCES["housecat6d_train"] = ("housecat6d", [a for a in _HC_ARCHIVES if a.startswith("scene")])
INDEX_SOURCES["housecat6d_test"] = ("housecat6d", [a for a in _HC_ARCHIVES if a.startswith("test_scene")])

SYNTH = config["data"]["synthetic"]
SYNTH_SPLITS = {fl: [sp for sp in ("train", "test") if SYNTH[fl][sp] > 0] for fl in ("real", "camera")}
SYNTHETIC_INDICES = [f"synthetic_{fl}_{sp}" for fl, sps in SYNTH_SPLITS.items() for sp in sps]


wildcard_constraints:
    group="nocs|housecat6d|synthetic_real|synthetic_camera",
    archive=r"[A-Za-z0-9_.\-]+\.(?:zip|tar|tar\.gz|tgz)",
    index_name="|".join(sorted(INDEX_SOURCES, key=len, reverse=True)),
    flavour="real|camera",
    split="train|test",


# Lookup tables used by the rules' input/params lambdas.
# The sources file of a group: workflow/sources.yaml, or the synthetic pack manifest playing its role offline.
SOURCES_FILE = {
    "nocs": "workflow/sources.yaml",
    "housecat6d": "workflow/sources.yaml",
    "synthetic_real": "data/synthetic_remote/real/manifest.yaml",
    "synthetic_camera": "data/synthetic_remote/camera/manifest.yaml",
}
# Groups whose sources file is workflow/sources.yaml: it is an input of download/extract only as
# ancient(), i.e. it must exist but editing it (filling in a sha256, say) re-runs nothing. Otherwise
# Snakemake would delete every downloaded archive (~100 GB of NOCS, the hand-placed HouseCat6D ones)
# before re-running the downloads. The synthetic manifests keep the mtime rule: they are rewritten
# together with the archives they describe.
SOURCES_INPUT = {g: ancient(f) if g in ("nocs", "housecat6d") else f for g, f in SOURCES_FILE.items()}


# Extraction markers an index needs, and its `yopo prepare` arguments.
INDEX_MARKERS = {n: [f"data/{g}/.extracted/{a}.json" for a in arcs] for n, (g, arcs) in INDEX_SOURCES.items()}
PREPARE_ARGS = {
    n: f"--dataset {n.rsplit('_', 1)[0]} --split {n.rsplit('_', 1)[1]} --root data/{g}"
    for n, (g, _) in INDEX_SOURCES.items()
}


rule data_download:
    conda:
        "../envs/yopo.yaml"
    """Fetch one archive: resume with HTTP Range, verify SHA-256 (sources.yaml), rename atomically.

    sources.yaml is an ancient() input: an edit of it re-runs nothing. After filling in a sha256,
    verify the archives already downloaded with `python -m yopo download --sources
    workflow/sources.yaml --dataset nocs --archive X --out data/raw/nocs/X` (a matching file is
    kept without a download; a mismatching one is downloaded again). After changing an entry's
    url, delete data/raw/<group>/<archive> by hand to download it again.
    """
    input:
        sources=lambda wc: SOURCES_INPUT[wc.group],
    output:
        "data/raw/{group}/{archive}",
    log:
        "logs/data/download_{group}_{archive}.log",
    benchmark:
        "benchmarks/data/download_{group}_{archive}.tsv"
    resources:
        gpu=0,
        mem_mb=500,
    threads: 1
    shell:
        "$YOPO_PYTHON -m yopo download --sources {input.sources} --dataset {wildcards.group}"
        " --archive {wildcards.archive} --out {output} > {log} 2>&1"


rule data_extract:
    conda:
        "../envs/yopo.yaml"
    """Extract one archive with yopo.io.safe_extract into data/<group>/<dest>; the marker is written last.

    A new archive re-extracts (files of its previous version that it no longer holds are removed);
    sources.yaml is an ancient() input, so after changing an entry's dest or strip delete
    data/<group>/.extracted/<archive>.json by hand to extract it again.
    """
    input:
        archive="data/raw/{group}/{archive}",
        sources=lambda wc: SOURCES_INPUT[wc.group],
    output:
        "data/{group}/.extracted/{archive}.json",
    log:
        "logs/data/extract_{group}_{archive}.log",
    benchmark:
        "benchmarks/data/extract_{group}_{archive}.tsv"
    resources:
        gpu=0,
        mem_mb=1000,
    threads: 1
    shell:
        "$YOPO_PYTHON -m yopo download --sources {input.sources} --dataset {wildcards.group}"
        " --archive {wildcards.archive} --extract {input.archive} --dest data/{wildcards.group}"
        " --marker {output} > {log} 2>&1"


rule data_prepare:
    conda:
        "../envs/yopo.yaml"
    """Convert one split (SPD rules for NOCS, toolbox layout for HouseCat6D) into an index + report.json."""
    input:
        markers=lambda wc: INDEX_MARKERS[wc.index_name],
    output:
        directory("results/index/{index_name}"),
    log:
        "logs/data/prepare_{index_name}.log",
    benchmark:
        "benchmarks/data/prepare_{index_name}.tsv"
    resources:
        gpu=0,
        mem_mb=lambda wc: 2000 if wc.index_name.startswith("synthetic") else 12000,
    threads: lambda wc: 1 if wc.index_name.startswith("synthetic") else 2
    params:
        args=lambda wc: PREPARE_ARGS[wc.index_name],
        # params.yaml is read by the command but is not an input (any edit would re-run every
        # conversion); a change of data.prepare (or data.synthetic below) re-runs through params.
        prepare=lambda wc: config["data"]["prepare"],
    shell:
        "$YOPO_PYTHON -m yopo prepare {params.args} --out {output} --params params.yaml"
        " --workers {threads} --no-progress > {log} 2>&1"


rule data_synthetic_generate:
    conda:
        "../envs/yopo.yaml"
    """Render one synthetic split in the official NOCS layout (data.synthetic of params.yaml)."""
    output:
        directory("data/synthetic_src/{flavour}_{split}"),
    log:
        "logs/data/synth_{flavour}_{split}.log",
    benchmark:
        "benchmarks/data/synth_{flavour}_{split}.tsv"
    resources:
        gpu=0,
        mem_mb=2000,
    threads: 1
    params:
        synthetic=lambda wc: config["data"]["synthetic"],
    shell:
        "OMP_NUM_THREADS=1 $YOPO_PYTHON -m yopo synth --out {output} --flavour {wildcards.flavour}"
        " --split {wildcards.split} --params params.yaml > {log} 2>&1"


rule data_synthetic_pack:
    conda:
        "../envs/yopo.yaml"
    """Pack the generated splits of a flavour into official-style zips + a file:// manifest (the 'server')."""
    input:
        lambda wc: [f"data/synthetic_src/{wc.flavour}_{sp}" for sp in SYNTH_SPLITS[wc.flavour]],
    output:
        "data/synthetic_remote/{flavour}/manifest.yaml",
    log:
        "logs/data/pack_{flavour}.log",
    benchmark:
        "benchmarks/data/pack_{flavour}.tsv"
    resources:
        gpu=0,
        mem_mb=1000,
    threads: 1
    shell:
        "$YOPO_PYTHON -m yopo download --pack {input} --flavour {wildcards.flavour}"
        " --out data/synthetic_remote/{wildcards.flavour} > {log} 2>&1"


rule data_synthetic:
    """All synthetic indices (REAL-like train/test, CAMERA-like train) through download/extract/prepare."""
    input:
        [f"results/index/{n}" for n in SYNTHETIC_INDICES],


rule data_nocs:
    """CAMERA25 and REAL275, train and test indices."""
    input:
        [f"results/index/{d}_{s}" for d in ("camera25", "real275") for s in ("train", "test")],


rule data_real275:
    input:
        ["results/index/real275_train", "results/index/real275_test"],


rule data_camera25:
    input:
        ["results/index/camera25_train", "results/index/camera25_test"],


rule data_housecat6d:
    input:
        ["results/index/housecat6d_train", "results/index/housecat6d_test"],
