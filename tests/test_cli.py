"""The command line as a whole: help text for every option, the shared options only where a
command uses them, train's defaults against the shipped models' recipe, and train's split."""
import os

import click
import pytest
import torch

from conftest import run_cli
from fmatch_cli.nn.checkpoint import SHIPPED, SHIPPED_DIR, read_checkpoint
from fmatch_cli.cli import cli
from fmatch_cli.train.trainer import find_split, training_files

COMMANDS = sorted(cli.commands)


def _options(name):
    return {p.name: p for p in cli.commands[name].params if isinstance(p, click.Option)}


@pytest.mark.parametrize("name", COMMANDS)
def test_every_visible_option_has_help_text(name):
    missing = [p.opts[0] for p in _options(name).values() if not p.hidden and not (p.help or "").strip()]
    assert not missing, f"fmatch {name}: options without help: {missing}"


def test_shared_options_only_where_the_command_uses_them():
    uses = {name: set(_options(name)) for name in COMMANDS}
    for name in COMMANDS:
        assert "quiet" in uses[name], name
    assert {n for n in COMMANDS if "device" in uses[n]} == {"match", "train"}
    assert {n for n in COMMANDS if "cache_dir" in uses[n]} == {"eval", "match", "preprocess", "train"}
    code, _, err = run_cli("preprocess", "x.off", "--device", "cpu")
    assert code == 2 and "No such option" in err


@pytest.mark.parametrize("option", [("--model", "smal"), ("--tta", "5"), ("--refine", "20"), ("--one-way",),
                                    ("--nearest",), ("--feature-weight", "2"), ("--coord-weight", "0"),
                                    ("--no-deform",)])
def test_zoomout_refuses_the_network_options(option, tmp_path):
    code, _, err = run_cli("match", "a.off", "b.off", "-o", str(tmp_path / "m.txt"), "--method", "zoomout", *option)
    assert code == 2 and option[0] in err and "zoomout" in err


def test_train_defaults_reproduce_the_shipped_recipe():
    """Sample size and loss weights of `fmatch train` are those stored in the shipped checkpoints."""
    opts = _options("train")
    shipped = [os.path.join(SHIPPED_DIR, f) for f in SHIPPED.values()]
    shipped = [p for p in shipped if os.path.exists(p)]
    if not shipped:
        pytest.skip("no shipped model installed")
    for path in shipped:
        train = read_checkpoint(path)["config"]["train"]
        assert opts["sample"].default == train["sample"], path
        for term, weight in train["weights"].items():
            assert opts[f"w_{term}"].default == weight, (path, term)
        assert opts["k"].default == read_checkpoint(path)["config"]["k"]


@pytest.fixture
def dataset(tmp_path):
    from test_train import write_spheres

    off = tmp_path / "set" / "off"
    off.mkdir(parents=True)
    write_spheres(str(off))
    return tmp_path / "set"


def _train(data, out, cache, *extra):
    return run_cli("train", "--data", data, "--steps", 1, "--k", 30, "--sample", 50, "--out", out,
                   "--cache-dir", cache, *extra)


def test_train_uses_the_data_sets_split_and_says_which_shapes(dataset, tmp_path):
    cache = tmp_path / "cache"
    code, _, err = _train(dataset, tmp_path / "all.pt", cache)
    assert code == 0, err
    assert "no split file" in err and "test shapes included" in err
    assert "training on 3 shapes (s0 ... s2)" in " ".join(err.split())
    (dataset / "train.txt").write_text("s0\ns2\nmissing\n")
    code, _, err = _train(dataset, tmp_path / "split.pt", cache)
    assert code == 0, err
    text = " ".join(err.split())
    assert f"split: {dataset / 'train.txt'}" in text and "training on 2 shapes (s0 ... s2)" in text
    assert "1 of its 3 names have no mesh" in text
    assert read_checkpoint(str(tmp_path / "split.pt"))["config"]["train"]["shapes"] == 2
    (tmp_path / "mine.txt").write_text("s1\ns2\n")
    code, _, err = _train(dataset / "off", tmp_path / "own.pt", cache, "--split", tmp_path / "mine.txt")
    assert code == 0 and "training on 2 shapes (s1 ... s2)" in " ".join(err.split()), err
    assert find_split(str(dataset / "off")) == str(dataset / "train.txt")  # the off/ folder finds it too


def test_init_with_resume_is_a_warning_and_val_every_needs_val_pairs(dataset, tmp_path):
    cache, out = tmp_path / "cache", tmp_path / "m.pt"
    code, _, err = _train(dataset, out, cache)
    assert code == 0, err
    before = read_checkpoint(str(out))["model"]
    code, _, err = _train(dataset, out, cache, "--resume", "--init", tmp_path / "other.pt")
    assert code == 0, err
    assert "--init" in err and "is ignored: --resume continues from" in " ".join(err.split())
    after = read_checkpoint(str(out))["model"]
    assert all(torch.equal(before[k], after[k]) for k in before)  # resumed at its end: unchanged
    code, _, err = _train(dataset, tmp_path / "v.pt", cache, "--val-every", 5)
    assert code == 2 and "--val-pairs" in err
    code, _, err = _train(dataset, tmp_path / "p.pt", cache, "--pose", "so3")
    assert code == 2 and "--pose needs --input xyz" in " ".join(err.split())


def test_xyz_training_records_the_pose(dataset, tmp_path):
    out = tmp_path / "xyz.pt"
    code, _, err = _train(dataset, out, tmp_path / "cache", "--input", "xyz")
    assert code == 0, err
    assert read_checkpoint(str(out))["config"]["model"]["rotation"] == "canonical"


def test_train_on_partial_shapes_records_the_options(dataset, tmp_path):
    out = tmp_path / "partial.pt"
    code, _, err = _train(dataset, out, tmp_path / "cache", "--partial", 1, "--partial-variants", 2)
    assert code == 0, err
    assert "partial shapes: 6 in the pool (3 plane cuts, 3 with holes," in " ".join(err.split())
    train = read_checkpoint(str(out))["config"]["train"]
    assert (train["partial"], train["partial_variants"]) == (1.0, 2)
    assert "partial_rng" in read_checkpoint(str(out))["train_state"]
    for bad in (["--partial", 2], ["--partial", -0.1]):
        code, _, err = _train(dataset, tmp_path / "bad.pt", tmp_path / "cache", *bad)
        assert code == 2 and "'--partial'" in err and "0<=x<=1" in err, err
        assert "Traceback" not in err
    code, _, err = _train(dataset, tmp_path / "bad.pt", tmp_path / "cache", "--partial-variants", 3)
    assert code == 2 and "--partial-variants needs --partial" in err, err
    code, _, err = _train(dataset, tmp_path / "bad.pt", tmp_path / "cache", "--partial-min-area", 0.3)
    assert code == 2 and "--partial-min-area needs --partial" in err, err
    code, _, err = _train(dataset, tmp_path / "bad.pt", tmp_path / "cache", "--partial", 1, "--partial-min-area", 0.9)
    assert code == 2 and "'--partial-min-area'" in err and "Traceback" not in err, err
    assert not (tmp_path / "bad.pt").exists()


def test_train_on_remeshed_shapes_records_the_options(dataset, tmp_path):
    out = tmp_path / "remesh.pt"
    code, _, err = _train(dataset, out, tmp_path / "cache", "--remesh", 1, "--remesh-variants", 2)
    assert code == 0, err
    assert "remeshed shapes: 6 in the pool (" in " ".join(err.split())
    ckpt = read_checkpoint(str(out))
    assert (ckpt["config"]["train"]["remesh"], ckpt["config"]["train"]["remesh_variants"]) == (1.0, 2)
    assert "remesh_rng" in ckpt["train_state"]
    code, _, err = _train(dataset, tmp_path / "bad.pt", tmp_path / "cache", "--remesh-variants", 3)
    assert code == 2 and "--remesh-variants needs --remesh" in err, err
    code, _, err = _train(dataset, tmp_path / "bad.pt", tmp_path / "cache", "--remesh", 1.5)
    assert code == 2 and "'--remesh'" in err and "Traceback" not in err, err
    assert not (tmp_path / "bad.pt").exists()


def test_train_on_small_parts_records_the_smallest_share(dataset, tmp_path):
    out = tmp_path / "small.pt"
    code, _, err = _train(dataset, out, tmp_path / "cache", "--partial", 1, "--partial-variants", 2,
                          "--partial-min-area", 0.25)
    assert code == 0, err
    assert read_checkpoint(str(out))["config"]["train"]["partial_min_area"] == 0.25


def test_train_with_more_holes_records_the_count(dataset, tmp_path):
    """--partial-holes MIN-MAX: recorded in the checkpoint; a bad value or one without --partial
    is a usage error (exit 2, no checkpoint)."""
    out = tmp_path / "holes.pt"
    code, _, err = _train(dataset, out, tmp_path / "cache", "--partial", 1, "--partial-variants", 2,
                          "--partial-holes", "4-6")
    assert code == 0, err
    assert read_checkpoint(str(out))["config"]["train"]["partial_holes"] == [4, 6]
    for bad in ("0-2", "5-3", "x", "2-21"):
        code, _, err = _train(dataset, tmp_path / "bad.pt", tmp_path / "cache", "--partial", 1, "--partial-holes", bad)
        assert code == 2 and "'--partial-holes'" in err and "Traceback" not in err, err
    code, _, err = _train(dataset, tmp_path / "bad.pt", tmp_path / "cache", "--partial-holes", "2-4")
    assert code == 2 and "--partial-holes needs --partial" in err, err
    assert not (tmp_path / "bad.pt").exists()


@pytest.mark.data
def test_split_files_of_the_benchmark_data(fmatch_data):
    smal = os.path.join(fmatch_data, "SMAL_r")
    if not os.path.isdir(os.path.join(smal, "off")):
        pytest.skip(f"SMAL_r not found in {fmatch_data}")
    split = find_split(smal)
    assert split == os.path.join(smal, "train.txt")
    names = {os.path.splitext(os.path.basename(f))[0] for f in training_files(smal, split)}
    with open(os.path.join(smal, "test.txt")) as fh:
        test = {ln.strip() for ln in fh if ln.strip()}
    assert len(names) == 32 and not names & test
    faust = os.path.join(fmatch_data, "FAUST_r")
    if os.path.isdir(faust):
        assert find_split(faust) is None  # no split file: train warns and uses every shape


def _documented_invocations(text):
    """(command, [option tokens]) of each `fmatch COMMAND ...` in a Markdown text: code-block
    lines (indented or fenced, with backslash continuations) and inline code spans."""
    import re

    found, lines, fenced, i = [], text.splitlines(), False, 0
    while i < len(lines):
        line = lines[i]
        if line.strip().startswith("```"):
            fenced = not fenced
        elif (fenced or line.startswith("    ")) and line.strip().startswith("fmatch "):
            cmd = line.strip()
            while cmd.endswith("\\") and i + 1 < len(lines):
                i += 1
                cmd = cmd[:-1] + " " + lines[i].strip()
            found.append(cmd.split("#")[0])
        else:
            found += re.findall(r"`(fmatch [^`]+)`", line)
        i += 1
    out = []
    for cmd in found:
        words = cmd.split()
        if len(words) < 2 or words[1] not in cli.commands:
            continue
        opts = []
        for w in words[2:]:
            for part in w.strip("[](),|").split("/"):
                if re.fullmatch(r"--?[a-z][a-z0-9-]*", part):
                    opts.append(part)
        out.append((words[1], opts))
    return out


def test_documented_commands_use_real_options():
    """Every option that README.md or docs/ show in an `fmatch COMMAND ...` line is an option of
    that command (docs/ also uses no deprecated name outside the table of renamed options)."""
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    docs = os.path.join(repo, "docs")
    pages = [os.path.join(repo, "README.md")] + [os.path.join(docs, f) for f in sorted(os.listdir(docs))
                                                  if f.endswith(".md")]
    checked = 0
    for page in pages:
        with open(page, encoding="utf-8") as fh:
            text = fh.read()
        if page.endswith("cli.md"):  # its table of renamed options names the old ones on purpose
            text = "\n".join(ln for ln in text.splitlines() if not ln.startswith("|"))
        for name, opts in _documented_invocations(text):
            params = [p for p in cli.commands[name].params if isinstance(p, click.Option)]
            known = {o: p.hidden for p in params for o in p.opts + p.secondary_opts} | {"-h": False, "--help": False}
            for o in opts:
                assert o in known, f"{os.path.basename(page)}: fmatch {name} has no option {o}"
                if page != pages[0]:
                    assert not known[o], f"{os.path.basename(page)}: fmatch {name} {o} is a deprecated name"
                checked += 1
    assert checked > 10


def test_print_config_shows_the_effective_settings(tmp_path):
    """--print-config prints the defaults as TOML, with --config and --set applied (--set last),
    and that output read back as --config gives the same settings."""
    import tomllib

    from fmatch_cli.settings import DEFAULTS

    code, out, _ = run_cli("match", "--print-config")
    assert code == 0 and tomllib.loads(out)["refine"]["start"] == DEFAULTS.refine.start
    cfg = tmp_path / "s.toml"
    cfg.write_text("[refine]\nstart = 20\nstep = 60\n[tta]\nconfident = 0.7\n")
    code, out, _ = run_cli("match", "--config", str(cfg), "--set", "refine.step=40", "--print-config")
    tree = tomllib.loads(out)
    assert code == 0 and (tree["refine"]["start"], tree["refine"]["step"], tree["tta"]["confident"]) == (20, 40, 0.7)
    again = tmp_path / "again.toml"
    again.write_text(out)
    assert run_cli("match", "--config", str(again), "--print-config")[1] == out


@pytest.mark.parametrize("args, words", [
    (("--set", "refine.nope=1"), "unknown setting 'refine.nope'"),
    (("--set", "refine.start=many"), "refine.start"),
    (("--set", "refine.start"), "SECTION.KEY=VALUE"),
    (("--set", "tta.scope=all"), "tta.scope"),                      # a fixed --tta N's scope, under auto
    (("--tta", "5", "--set", "tta.confident=0.7"), "tta.confident"),  # the auto rule's, under a fixed N
    (("--set", "partial.rigid=false", "--set", "partial.anchored=true"), "partial.anchored"),
    (("--set", "refine.both_ways=false", "--set", "refine.transport=true"), "refine.transport"),
    (("--model", "faust", "--set", "pose.coord_weight=2"), "pose.coord_weight"),  # a WKS model
    (("--full", "--set", "partial.min_boundary=0.2"), "partial.min_boundary"),  # detection decided by hand
])
def test_settings_that_cannot_take_effect_are_usage_errors(args, words, tmp_path):
    code, _, err = run_cli("match", "a.off", "b.off", "-o", str(tmp_path / "m.txt"), *args)  # before any reading
    assert code == 2 and words in err and "Traceback" not in err, err


def test_a_bad_config_file_is_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[refine\nstart = 1\n")
    code, _, err = run_cli("match", "--config", str(bad), "--print-config")
    assert code == 3 and "not valid TOML" in err and len(err.strip().splitlines()) == 1
    code, _, err = run_cli("match", "--config", str(tmp_path / "missing.toml"), "--print-config")
    assert code != 0 and "missing.toml" in err and "Traceback" not in err


def test_an_old_expert_flag_still_works_and_says_its_setting(tmp_path):
    code, out, err = run_cli("match", "--refine", "20", "--one-way", "--print-config")
    assert code == 0 and "--set refine.start=20" in err and "--set refine.both_ways=false" in err
    assert "start = 20" in out and "both_ways = false" in out
