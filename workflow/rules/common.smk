# Shared names, wildcard constraints and input functions of the YOPO workflow.
#
# What the rules compute (all under results/; logs under logs/, benchmarks under benchmarks/):
#   results/index/<name>/                                   annotation index folders (data.smk)
#   results/init/<backbone>_<categories>_init.pth           COCO-DINO (or from-scratch) initialisation (init.smk)
#   results/runs/<suite>/<backbone>/<variant>/<stage>/      one training run: model.pt, checkpoints/, metrics/
#   results/predictions/<suite>/<backbone>/<variant>/<stage>/<dataset>.npz   (+ results/viz/... PNGs)
#   results/<dataset>_<backbone>[_<stage>].json, results/ablation/<table>/<variant>.json   metrics
#   results/bench/inference_<backbone>.json, tables/<table>.md
#
# <suite> is a training recipe of params.yaml `workflow.suites` (nocs, housecat6d, synthetic);
# <stage> is joint (first training) or rft (fine-tuning of the joint model on the suite's
# `finetune` indices); <variant> is `base` or a named variant of params.yaml `variants:`.
# Only argument choosing lives here: the work is done by `python -m yopo <command>`.
import difflib
import functools
import os
import re
import sys

sys.path.insert(0, workflow.basedir)

from yopo.categories import CATEGORY_SETS  # noqa: E402
from yopo.config import RESUME_FREE_PARAMS, apply_variant, variant_names, without_keys  # noqa: E402
from yopo.evaluation.tables import TABLE_TARGETS  # noqa: E402

# The interpreter running Snakemake runs the jobs too, so `python -m yopo` needs no activated venv.
# It reaches the shell commands as $YOPO_PYTHON (the jobs inherit the environment), not as a
# param: a param is a rerun trigger, and one interpreter has several paths (`.venv/bin/python`,
# `python3`, a moved checkout), none of which changes what a job computes.
PY = sys.executable
os.environ["YOPO_PYTHON"] = PY


envvars:
    "YOPO_PYTHON",  # (set just above) passed on to the jobs of a cluster executor too


WF = config["workflow"]
SUITES = sorted(WF["suites"])
DATASETS = sorted(WF["test_sets"])
BACKBONES = sorted(WF["backbones"])
VARIANTS = ["base"] + variant_names(config)
STAGES = ["joint", "rft"]
# A training run folder (yopo train) holds model.pt (final weights, written last), checkpoints/last.pt
# (for resumption), metrics/train.tsv and metrics/eval.tsv (curves) and metrics.json (summary).


def _dotted_diff(a, b, prefix=""):
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b), key=str):
            out += _dotted_diff(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [prefix.rstrip(".")]


def _require_params_file_config():
    """The yopo commands read params.yaml itself, so Snakemake's config must be exactly that file:
    a --config / --configfile override would reach the rules' params but not the commands."""
    from snakemake.utils import validate

    from yopo.config import load_yaml
    from yopo.io import ConfigError

    try:  # strictly, as the commands read it: a key given twice stops here with its line
        ref = load_yaml("params.yaml") or {}
    except ConfigError as exc:
        raise WorkflowError(str(exc)) from None
    validate(ref, os.path.join(workflow.basedir, "workflow", "schemas", "params.schema.yaml"))  # same defaults
    diff = _dotted_diff(ref, dict(config))
    if diff:
        raise WorkflowError(
            "the Snakemake config differs from params.yaml in " + ", ".join(diff[:8])
            + ("..." if len(diff) > 8 else "")
            + ": --config/--configfile overrides are not seen by the yopo commands (they read params.yaml). "
            "Edit params.yaml instead, or let DVC do it: dvc exp run -S key=value"
        )


_require_params_file_config()


def _require_fixed_layout():
    """The rules, dvc.yaml and the docs name data/ and results/ literally, so those two `paths` keys
    only steer the yopo commands: another value would split the files between two trees. Refuse it
    instead of ignoring it."""
    for key, fixed in (("data", "data"), ("results", "results")):
        if config["paths"][key] != fixed:
            raise WorkflowError(
                f"params.yaml: paths.{key}: {config['paths'][key]!r}: the workflow's layout is fixed to "
                f"{fixed}/ (Snakefile rules and dvc.yaml); link {fixed}/ to another disk instead")


_require_fixed_layout()

# Which result file fills which row of which paper table: yopo.evaluation.tables (the one mapping).
TABLE_FILES = {name: [f"results/{rel}" for _, rel in rows] for name, rows in TABLE_TARGETS.items()}
TABLES = sorted(TABLE_FILES)
# (table, variant) of every ablation row, i.e. every results/ablation/<table>/<variant>.json of the mapping.
ABLATIONS = sorted(
    tuple(f[len("results/ablation/") : -len(".json")].split("/"))
    for files in TABLE_FILES.values()
    for f in files
    if re.fullmatch(r"results/ablation/[^/]+/[^/]+\.json", f)
)


def _alt(names):
    return "|".join(re.escape(n) for n in sorted(set(names), key=len, reverse=True))


wildcard_constraints:
    suite=_alt(SUITES),
    dataset=_alt(DATASETS),
    backbone=_alt(BACKBONES),
    variant=_alt(VARIANTS),
    stage=_alt(STAGES),
    table=_alt(TABLES),
    categories=_alt(CATEGORY_SETS),


# --------------------------------------------------------------------------- valid targets


def valid_targets():
    """Every target a user may type (listed when a target is unknown)."""
    out = []
    for d in DATASETS:
        has_rft = bool(WF["suites"][WF["test_sets"][d]["suite"]].get("finetune"))
        for b in BACKBONES:
            out.append(f"results/{d}_{b}.json")
            out += [f"results/{d}_{b}_{s}.json" for s in STAGES if s == "joint" or has_rft]
    out += [f"results/ablation/{t}/{v}.json" for t, v in ABLATIONS]
    out += [f"results/bench/inference_{b}.json" for b in BACKBONES]
    out += [f"tables/{t}.md" for t in TABLES]
    return out


# A path under results/ or tables/ that no rule builds falls through to rule unknown_result /
# unknown_table, whose patterns exclude every valid name (so they never compete with a real rule).
_VALID_TOP = rf"(?:{_alt(DATASETS)})_(?:{_alt(BACKBONES)})(?:_(?:{_alt(STAGES)}))?\.json$"
_VALID_ABL = rf"ablation/(?:{_alt(TABLES)})/(?:{_alt(VARIANTS)})\.json$"
UNKNOWN_RESULT = rf"(?!{_VALID_TOP})(?!{_VALID_ABL})(?:[^/]+|ablation/[^/]+/[^/]+)"
UNKNOWN_TABLE = rf"(?!(?:{_alt(TABLES)})\.md$)[^/]+"


def unknown_target(kind):
    """Input function that stops the DAG with the list of valid targets (and the closest ones)."""

    def fail(wildcards):
        name = f"results/{wildcards.name}.json" if kind == "result" else f"tables/{wildcards.name}.md"
        valid = valid_targets()
        close = difflib.get_close_matches(name, valid, n=3, cutoff=0.6)
        hint = f"did you mean {', '.join(close)}? " if close else ""
        raise WorkflowError(
            f"unknown target {name!r}: {hint}valid targets are:\n  " + "\n  ".join(valid)
            + f"\n(datasets: {', '.join(DATASETS)}; backbones: {', '.join(BACKBONES)}; "
            f"tables: {', '.join(TABLES)}; variants: params.yaml variants:)"
        )

    return fail


# --------------------------------------------------------------------------- resolution


def _check(kind, value, valid):
    if value not in valid:
        close = difflib.get_close_matches(value, valid, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise WorkflowError(f"unknown {kind} {value!r}{hint}; valid {kind}s: {', '.join(valid)}")
    return value


def suite_of(name):
    return WF["suites"][_check("suite", name, SUITES)]


def test_set(dataset):
    return WF["test_sets"][_check("dataset", dataset, DATASETS)]


def index_dir(name):
    """The folder of the annotation index ``name`` (built by the rules of workflow/rules/data.smk)."""
    return f"results/index/{name}"


def run_variant(suite, backbone, variant):
    """The params variant a run trains with: the backbone's, then the suite's, then the named one
    (later ones win: the synthetic suite's time budget overrides the tiny model's schedule)."""
    parts = [WF["backbones"][backbone]["variant"], suite_of(suite).get("variant")]
    if _check("variant", variant, VARIANTS) != "base":
        parts.append(variant)
    parts = [p for p in parts if p]
    return "+".join(parts) if parts else "base"


# Params sections that change what a training run computes (read through `params:`, so a
# change re-runs exactly the runs it affects), less the keys a run may also resume under
# (yopo.config.RESUME_FREE_PARAMS: logging and evaluation frequencies, loader workers and cache,
# `data.prepare` and `data.synthetic`, which reach a run through its index, and `distributed`,
# whose process count reaches it as a resource).
TRAIN_SECTIONS = ("seed", "model", "matcher", "loss", "train", "finetune", "data")


@functools.lru_cache(maxsize=None)
def _train_config_json(suite, backbone, variant, stage):
    import json

    name = run_variant(suite, backbone, variant)
    p = apply_variant(config, name)
    keep = without_keys({k: p[k] for k in TRAIN_SECTIONS if k in p}, RESUME_FREE_PARAMS)
    if stage == "joint":
        keep.pop("finetune", None)
    return json.dumps(keep, sort_keys=True)


def train_config(wildcards, stage):
    import json

    return json.loads(_train_config_json(wildcards.suite, wildcards.backbone, wildcards.variant, stage))


@functools.lru_cache(maxsize=None)
def canonical_variant(suite, backbone, variant):
    """The first of base, then the variants in name order, that trains exactly like ``variant``.

    Table rows that are the same paper run (e.g. Table 3 row 6 = Table 4 row 5, or a row and its
    RFT row's joint stage) therefore share one training run instead of repeating it.
    """
    mine = _train_config_json(suite, backbone, variant, "rft")
    for other in VARIANTS:
        if other == variant:
            return variant
        # only names that say this backbone (base takes the backbone of the path)
        if other != "base" and backbone_of_variant(other) != backbone:
            continue
        if _train_config_json(suite, backbone, other, "rft") == mine:
            return other
    return variant


def run_dir(suite, backbone, variant, stage):
    return f"results/runs/{suite}/{backbone}/{variant}/{stage}"


def train_indices(wildcards, stage):
    s = suite_of(wildcards.suite)
    names = s["joint"] if stage == "joint" else s.get("finetune", [])
    if not names:
        raise WorkflowError(
            f"suite {wildcards.suite!r} has no fine-tuning stage (params.yaml workflow.suites."
            f"{wildcards.suite}.finetune is empty); ask for the joint model instead"
        )
    return [index_dir(n) for n in names]


@functools.lru_cache(maxsize=None)
def backbone_of_variant(variant):
    """The backbone wildcard a named variant trains (its `model.backbone`, after the defaults)."""
    bb = apply_variant(config, variant)["model"]["backbone"]
    return {"resnet_tiny": "tiny"}.get(bb, bb)


def gpus(wildcards):
    """GPUs a training job asks for: distributed.gpus_per_node (one node), none for CPU backbones."""
    if not WF["backbones"][wildcards.backbone]["gpu"]:
        return 0
    d = config["distributed"]
    if d["nodes"] != 1:
        raise WorkflowError(
            f"distributed.nodes={d['nodes']}: the Snakemake rules launch single-node torchrun jobs; "
            "set nodes: 1 (and gpus_per_node), or launch multi-node torchrun yourself"
        )
    return d["gpus_per_node"]


def processes(wildcards):
    """Training processes of a job: one per GPU, or `cpu_processes` (DDP on Gloo) for a CPU backbone.

    CPU DDP keeps the global batch; on 2 cores it measured no faster than one 2-thread process for
    the tiny model (the default is 1), it pays off on machines with many cores per job. (Two 1-thread
    processes at global batch 4 give 1.56x the images/s of the shipped batch 2, but 0.65x the steps,
    and scored lower in the demo's 15 minutes.)"""
    n = gpus(wildcards)
    return n if n else WF["backbones"][wildcards.backbone].get("cpu_processes", 1)


def train_threads(wildcards):
    """CPU cores of a training job: 8 per GPU (data loading), 8 for a CPU run (scaled down to --cores)."""
    return 8 * max(1, gpus(wildcards))


def omp_threads(wildcards, threads):
    """OpenMP threads of each torchrun process: the job's cores shared by its processes."""
    return max(1, threads // processes(wildcards))


def one_gpu(wildcards):
    return 1 if WF["backbones"][wildcards.backbone]["gpu"] else 0


def mem_mb(wildcards):
    return WF["backbones"][wildcards.backbone]["mem_mb"]


def runtime_min(wildcards):
    return WF["backbones"][wildcards.backbone]["runtime_min"]


# --------------------------------------------------------------------------- evaluation inputs


def predictions(suite, backbone, variant, stage, dataset):
    return f"results/predictions/{suite}/{backbone}/{canonical_variant(suite, backbone, variant)}/{stage}/{dataset}.npz"


def final_predictions(wildcards):
    """results/<dataset>_<backbone>.json: the test set's `final` stage (REAL275: joint + RFT)."""
    ts = test_set(wildcards.dataset)
    return predictions(ts["suite"], wildcards.backbone, "base", ts["final"], wildcards.dataset)


def stage_predictions(wildcards):
    """results/<dataset>_<backbone>_<stage>.json."""
    ts = test_set(wildcards.dataset)
    return predictions(ts["suite"], wildcards.backbone, "base", wildcards.stage, wildcards.dataset)


def ablation_test_set(variant):
    return config["variants"][variant].get("test_set") or WF["ablation_test_set"]


def ablation_predictions(wildcards):
    """results/ablation/<table>/<variant>.json: the variant's run (stage `variants.<v>.stage`, default
    joint) on its test set (`variants.<v>.test_set`, default `workflow.ablation_test_set`)."""
    if (wildcards.table, wildcards.variant) not in ABLATIONS:
        here = [v for t, v in ABLATIONS if t == wildcards.table]
        raise WorkflowError(
            f"variant {wildcards.variant!r} is not a row of table {wildcards.table!r} "
            f"(yopo.evaluation.tables.TABLE_TARGETS); its rows: {', '.join(here) or '(none)'}"
        )
    v = config["variants"][wildcards.variant]
    ds = ablation_test_set(wildcards.variant)
    ts = test_set(ds)
    return predictions(ts["suite"], backbone_of_variant(wildcards.variant), wildcards.variant,
                       v.get("stage", "joint"), ds)


def nms_flags():
    """`yopo predict` NMS flags of params.yaml `evaluation` (explicit, so the rule's params change with them).

    The keys are read with [], as `top_n`: the schema validation in the Snakefile fills their defaults.
    """
    ev = config["evaluation"]
    if ev["nms_iou"] is None:
        return "--nms-iou 0"
    return f"--nms-iou {ev['nms_iou']} --{'' if ev['nms_class_wise'] else 'no-'}nms-class-wise"


def protocol_of(dataset):
    return test_set(dataset)["protocol"]


# --------------------------------------------------------------------------- tables


def table_inputs(wildcards):
    """The result files of every row of table ``wildcards.table``."""
    return TABLE_FILES[_check("table", wildcards.table, TABLES)]


# --------------------------------------------------------------------------- COCO-DINO initialisation (init.smk)
import json as _json

from yopo.model.checkpoints import SOURCES as _WEIGHT_SOURCES, default_source as _default_source  # noqa: E402

_WEIGHT_FILES = {s.filename: name for name, s in _WEIGHT_SOURCES.items()}


def init_variant(backbone):
    return WF["backbones"][backbone]["variant"] or "base"


def init_source(backbone):
    """Declared source name (or 'scratch') of a backbone wildcard's init."""
    v = init_variant(backbone)
    m = apply_variant(config, v)["model"]
    src = m["init"]["source"]
    return _default_source(m["backbone"], m["num_feature_levels"]) if src == "auto" else src


def suite_categories(suite):
    """Category set of a suite's datasets (params.yaml workflow.suites.<suite>.categories): gives K of its init."""
    return suite_of(suite).get("categories", "nocs")


def init_file(wildcards):
    """The init checkpoint a joint run starts from: its backbone's, with the K of its suite's category set."""
    return f"results/init/{wildcards.backbone}_{suite_categories(wildcards.suite)}_init.pth"


def init_weights(wildcards):
    src = init_source(wildcards.backbone)
    if src == "scratch":
        return []
    return [f"{config['paths']['resources']}/weights/{_WEIGHT_SOURCES[src].filename}"]


def init_args(wildcards, input):
    src = init_source(wildcards.backbone)
    return "--from-scratch" if src == "scratch" else f"--source {src} --weights {input.weights[0]}"


def _sections_json(variant, sections):
    """The named params sections of ``variant`` (a `run_variant` name) as canonical JSON: a rule's
    rerun trigger for what its command reads."""
    p = apply_variant(config, variant)
    return _json.dumps({k: p[k] for k in sections}, sort_keys=True)


def bench_config(backbone):
    """The params sections `yopo bench` reads for ``backbone`` (its network and post-processing)."""
    return _sections_json(run_variant("nocs", backbone, "base"), ("model", "evaluation"))


def init_model_config(wildcards):
    return _sections_json(init_variant(wildcards.backbone), ("seed", "model"))
