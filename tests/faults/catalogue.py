"""The bad-input catalogue: ONE table, used by the tests and rendered into the README.

Each :class:`Fault` is one kind of bad input. ``tests/faults/test_bad_input.py`` has one
builder per id (it makes the bad file and the ``python -m yopo`` command line) and asserts,
for every row: a non-zero exit (2, a :class:`yopo.io.YopoError`), a one-line message that
names the file (or option) and contains every string of ``names``, and no partial output.
``test_readme_matches_catalogue`` keeps the README section equal to :func:`render_markdown`.

Render (or rewrite the README section) with::

    python tests/faults/catalogue.py            # print the Markdown
    python tests/faults/catalogue.py --write    # update README.md between the faults markers
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

README = Path(__file__).resolve().parents[2] / "README.md"
BEGIN, END = "<!-- faults:begin -->", "<!-- faults:end -->"


@dataclass(frozen=True)
class Fault:
    id: str  # test id: tests/faults/test_bad_input.py::test_bad_input[<id>]
    area: str  # params | data | checkpoint | results | download | predict
    fault: str  # what is wrong with the input
    command: str  # the command that meets it
    sees: str  # what the user sees (stderr, after ``error: ``); <...> are placeholders
    names: tuple[str, ...]  # strings the message must contain (besides the file / option)
    gap: str = ""  # not delivered yet: what happens today (the test is a strict xfail until fixed)


CATALOGUE: tuple[Fault, ...] = (
    # ----------------------------------------------------------------- params
    Fault("params_misspelt_key", "params", "misspelt key in params.yaml (`train.lr_drp_epochs`)", "train",
          "`<params>: train.lr_drp_epochs: unknown key (did you mean 'lr_drop_epochs'?); allowed keys: ...`",
          ("train.lr_drp_epochs", "lr_drop_epochs")),
    Fault("params_wrong_type", "params", "wrong type (`train.lr: fast`)", "train",
          "`<params>: train.lr: 'fast' is not of type 'number'`", ("train.lr", "fast")),
    Fault("params_out_of_range", "params", "value out of range (`train.epochs: -1`)", "train",
          "`<params>: train.epochs: -1 is less than the minimum of 1`", ("train.epochs", "-1")),
    Fault("params_unknown_variant", "params", "unknown ablation variant (`--variant tinny`)", "train",
          "`<params>: unknown variant 'tinny' (did you mean 'tiny'?); valid variants: ...`", ("tinny", "tiny")),
    Fault("params_misspelt_override", "params", "misspelt `--set` key (`--set model.backbon=r50`)", "train",
          "`<params>: model.backbon: unknown key (did you mean 'backbone'?)`", ("model.backbon", "backbone")),
    Fault("params_missing_file", "params", "params file does not exist", "train",
          "`<params>: params file not found`", ("params file not found",)),
    Fault("params_nan", "params", "NaN for a number (`train.lr: .nan`; it passes every range check)", "train",
          "`<params>: train.lr: nan is not allowed (NaN and infinity are not usable values)`", ("train.lr", "nan")),
    Fault("params_float_for_integer", "params", "a float for an integer key (`train.warmup_steps: 1000.0`)", "train",
          "`<params>: train.warmup_steps: 1000.0 is not of type 'integer' (write the integer 1000)`",
          ("train.warmup_steps", "integer")),
    Fault("params_duplicate_key", "params", "a key given twice in one section (YAML would keep the last)", "train",
          "`<params>:<line>: train.lr_drop_epochs: duplicate key 'lr_drop_epochs' (first on line <line>); ...`",
          ("train.lr_drop_epochs", "duplicate key")),
    Fault("params_malformed_override", "params", "malformed `--set` value (`--set 'train.adam_betas=[0.9, 0.99'`)",
          "train", "`override 'train.adam_betas=[0.9, 0.99': train.adam_betas: not valid YAML (...)`",
          ("train.adam_betas", "not valid YAML")),
    # ----------------------------------------------------------------- data
    Fault("data_missing_root", "data", "dataset root does not exist", "prepare",
          "`<root>/Real/test: split folder not found (expected the official layout, ...)`", ("split folder not found",)),
    Fault("data_empty_split", "data", "empty split (scene folders without frames)", "prepare",
          "`<root>/Real/test: empty split (no XXXX_color.png / _meta.txt frames under any scene folder)`", ("empty split",)),
    Fault("data_truncated_png", "data", "truncated PNG (`_color.png` cut in half)", "prepare",
          "`<scene>/0000_color.png: truncated PNG (no IEND chunk at the end)`", ("_color.png", "truncated")),
    Fault("data_image_size_mismatch", "data", "mask of another size than its colour image", "prepare",
          "`<scene>/0000_mask.png: size 80x60 differs from the colour image 160x120`", ("_mask.png", "differs")),
    Fault("data_unknown_class_id", "data", "unknown class id in `_meta.txt`", "prepare",
          "`<scene>/0000_meta.txt:1: unknown class id 9 (valid 0..6, 0 = distractor)`", ("_meta.txt:1", "unknown class id 9")),
    Fault("data_malformed_meta", "data", "malformed `_meta.txt` line", "prepare",
          "`<scene>/0000_meta.txt:1: instance and class ids must be integers, got 'one can x'`", ("_meta.txt:1", "integers")),
    Fault("data_mask_meta_disagree", "data", "mask and meta disagree (no mask instance is listed in `_meta.txt`)",
          "prepare", "`<root>/Real/test: no image kept out of 4 (dropped: {'no_valid_instance': 4}); nothing written to <out>`",
          ("no image kept",)),
    Fault("data_nonrotation_pose", "data", "non-rotation GT pose (sheared `gt_RTs` in the NOCS result pickle)",
          "prepare", "`<pkl>: gt_RTs[0] is not s x a rotation (anisotropic or sheared)`", ("gt_RTs[", "rotation")),
    Fault("data_nan_pose", "data", "NaN GT pose in the NOCS result pickle", "prepare",
          "`<pkl>: gt_RTs[0] has det(sR) = nan (NaN or not a proper scaled rotation)`", ("gt_RTs[", "nan")),
    Fault("data_negative_model_size", "data", "negative metric model size (`obj_models/real_train/<model>.txt`)",
          "prepare", "`<model>.txt: invalid metric size [...]`", (".txt", "invalid metric size")),
    Fault("data_image_wrong_size_for_K", "data", "image of the wrong size for its K (replaced after `prepare`)",
          "train", "`<image>: image is 80x60, index <idx> says 160x120`", ("_color.png", "80x60", "160x120")),
    Fault("data_not_an_index", "data", "training index folder that is not an index", "train",
          "`<dir>: neither an index folder nor a prepared dataset under results/index (run ...)`",
          ("neither an index folder",)),
    # ----------------------------------------------------------------- checkpoints
    Fault("ckpt_mismatched_shapes", "checkpoint", "init checkpoint with mismatched shapes (other widths)", "train",
          "`<init.pt>: does not fit the model built from params (...; shape mismatch N: ...)`", ("shape mismatch",)),
    Fault("ckpt_other_architecture", "checkpoint", "checkpoint of another architecture (a plain MLP state dict)",
          "predict", "`<ckpt>: weights do not fit the network of its params (missing 175 keys e.g. [...], unexpected ...)`",
          ("do not fit", "missing")),
    Fault("ckpt_truncated", "checkpoint", "truncated checkpoint", "predict",
          "`<ckpt>: not a readable checkpoint (truncated or corrupt; OSError: ...)`",
          ("not a readable checkpoint",)),
    Fault("ckpt_code_execution", "checkpoint", "checkpoint whose pickle would run `os.system`", "predict",
          "`<ckpt>: refused to load checkpoint: disallowed global posix.system (...)`", ("disallowed global", "system")),
    # ----------------------------------------------------------------- result pickles / predictions
    Fault("results_mismatched_lengths", "results", "result pickle with mismatched array lengths (`pred_scores`)",
          "evaluate", "`<pkl>: image '<id>': field pred_scores has 1 rows but the class ids give 2`", ("pred_scores", "rows")),
    Fault("results_nan_pose", "results", "NaN in a predicted pose (`pred_RTs`)", "evaluate",
          "`<pkl>: image '<id>': field pred_RTs or pred_scales contains NaN or inf`", ("pred_RTs", "NaN")),
    Fault("results_nonrotation_pose", "results", "predicted pose that is not a scaled rotation (det < 0)", "evaluate",
          "`<pkl>: image '<id>': field pred_RTs[0] has det ... <= 0 (not a scaled rotation)`", ("pred_RTs[0]", "det")),
    Fault("results_unknown_class", "results", "unknown class id in a result pickle (`pred_class_ids` = 7)", "evaluate",
          "`<pkl>: image '<id>': field pred_class_ids[0] is an unknown class id 7 (valid 1..6: bottle, ...)`",
          ("pred_class_ids[0]", "unknown class id 7")),
    Fault("results_negative_size", "results", "negative size (`gt_scales`)", "evaluate",
          "`<pkl>: image '<id>': field gt_size[0] = [...] is not positive`", ("size", "not positive")),
    Fault("results_missing_field", "results", "result pickle without `pred_RTs`", "evaluate",
          "`<pkl>: image '<id>': field pred_RTs is missing (result pickles need ...)`", ("pred_RTs", "missing")),
    Fault("results_duplicate_image", "results", "duplicate image ids (the same image in two result pickles)",
          "evaluate", "`<pkl>: image '<id>' appears twice (also in <pkl>)`", ("twice",)),
    Fault("results_top_n_below_one", "results", "`--top-n -3` (a negative slice bound would drop detections)",
          "evaluate", "`--top-n -3: must be an integer, at least 1 (detections kept per image)`", ("at least 1",)),
    Fault("results_code_execution", "results", "result pickle whose `__reduce__` would run `os.system`", "evaluate",
          "`<pkl>: refused to unpickle global posix.system (result pickles may contain only ...)`",
          ("refused to unpickle global", "system")),
    Fault("results_truncated", "results", "truncated result pickle", "evaluate",
          "`<pkl>: not a readable pickle (UnpicklingError: ...)`", ("not a readable pickle",)),
    Fault("predictions_unknown_image", "results", "predictions for an unknown image (`viz --image-id` not in them)",
          "viz", "`<preds>: image 'Real/test/scene_9/0000' is not in the predictions`", ("scene_9/0000",)),
    # ----------------------------------------------------------------- download / archives
    Fault("download_checksum_mismatch", "download", "checksum mismatch of a downloaded archive", "download",
          "`<url>: SHA-256 mismatch after a fresh download (expected <hex>, got <hex>) ... Nothing was kept.`",
          ("SHA-256 mismatch", "expected")),
    Fault("download_corrupt_archive", "download", "corrupt archive (CRC mismatch inside the zip)", "download --extract",
          "`<zip>: corrupt or truncated archive (BadZipFile: Bad CRC-32 for file ...)`", ("corrupt",)),
    Fault("download_unsafe_archive", "download", "zip-slip archive (member `../../evil.txt`)", "download --extract",
          "`<zip>: member '../../evil.txt' escapes the destination with '..'`", ("../../evil.txt", "escapes")),
    # ----------------------------------------------------------------- predict
    Fault("predict_zero_focal", "predict", "K with zero focal length (`--intrinsics 0,591,320,240`)", "predict",
          "`--intrinsics '0,591,320,240': not a pinhole K (fx, fy > 0, last row 0 0 1): ...`", ("--intrinsics", "fx")),
    Fault("predict_truncated_image", "predict", "truncated input image", "predict",
          "`<img>: missing, unreadable or not an image`", ("unreadable",)),
    # ----------------------------------------------------------------- outputs
    Fault("data_out_not_an_index", "data", "`--out` an existing folder that is not an index (it would be replaced)",
          "prepare", "`<out>: exists and is not an annotation index (no meta.json); refusing to replace it`",
          ("not an annotation index",)),
)


def render_markdown() -> str:
    """The README table of :data:`CATALOGUE`."""
    rows = ["| # | Fault | Command | What the user sees (exit code 2, stderr) | Test id |",
            "|---|---|---|---|---|"]
    for i, f in enumerate(CATALOGUE, 1):
        sees = f"**not yet** (today: {f.gap}); intended: {f.sees}" if f.gap else f.sees
        rows.append(f"| {i} | {f.fault} | `{f.command}` | {sees} | `{f.id}` |")
    return "\n".join(rows) + "\n"


GUARANTEES = """\
### Faults: what we guarantee, and how it is tested

- **Data files cannot run code.** Result pickles are read by a restricted unpickler that allows only
  numpy arrays/dtypes/scalars and builtin containers; checkpoints by `torch.load(weights_only=True)` with
  one extra allowed class (`argparse.Namespace`, used by the official DINO files). Anything else is refused
  with an error naming the file and the global; the refused module is never even imported
  (`tests/faults/test_untrusted.py`: `os.system`, `subprocess`, `exec`, `eval`, `getattr`, numpy's
  `runstring`, `INST`/`STACK_GLOBAL` opcodes, payloads nested in containers and object arrays).
- **Archives cannot write outside their folder.** Absolute paths, `..`, members written through a link,
  links pointing outside (also through chains of links), hard links to anything but an earlier member,
  device files, FIFOs and sockets are refused before anything is written; permissions follow tarfile's
  `filter='data'`; a corrupt archive leaves nothing behind (`tests/faults/test_archives.py`). Extraction
  and checksums stream in 1 MiB chunks (memory does not grow with the archive).
- **Nothing half-written passes as done.** Every output is written to a temporary in the same folder,
  fsync'ed and renamed (`yopo.io.atomic_write`); a full disk raises `DiskFullError` and leaves the
  previous file (e.g. the last checkpoint) intact; temporaries of killed writers are removed by
  `yopo.io.clean_stale_temps`, which keeps those of live writers (`tests/test_io.py`; a resumed training
  run's checkpoint folder: `tests/train/test_resume.py`).
- **Interrupted work resumes.** Download, extraction, evaluation and table writing (default suite), and
  synthetic generation, preparation, training (bitwise-equal weights after `--resume`), prediction and
  the whole Snakemake data chain (`-m slow`) are killed with SIGKILL at a random time or just before
  their k-th rename; no half-written output is visible afterwards, and re-running the same command
  or Snakemake target completes with outputs equal to an uninterrupted run's
  (`tests/faults/test_interrupts.py`). When the kill falls between a job's end and Snakemake's own
  bookkeeping, Snakemake asks for `--rerun-incomplete`; the outputs it flags are complete (checked).
  Known gap: a killed extraction or synthetic generation leaves its hidden staging folder behind
  (strict xfail tests name the functions).
- **Bad input fails early and clearly**: exit code 2 and one line naming the file and the field, and no
  partial output. The catalogue (`tests/faults/catalogue.py` renders this table; the tests and this README
  cannot drift, `test_readme_matches_catalogue`):
"""


def render_section() -> str:
    return f"{BEGIN}\n{GUARANTEES}\n{render_markdown()}{END}"


def readme_section(text: str) -> str:
    start, end = text.index(BEGIN), text.index(END) + len(END)
    return text[start:end]


def write_readme(path: Path = README) -> bool:
    """Replace the README section; returns whether it changed."""
    text = path.read_text(encoding="utf-8")
    new = text.replace(readme_section(text), render_section())
    if new != text:
        sys.path.insert(0, str(path.parent))
        from yopo.io import write_text_atomic

        write_text_atomic(path, new)
    return new != text


if __name__ == "__main__":
    if "--write" in sys.argv[1:]:
        print("README.md updated" if write_readme() else "README.md already up to date")
    else:
        print(render_section())
