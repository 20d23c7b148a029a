"""settings.py: one typed tree of every tuned value, --set parsing and checks, TOML round trip,
the documented key list, and that no tuned constant is left at module level elsewhere."""
import ast
import os
import re

import pytest

from conftest import REPO
from fmatch_cli import settings as S
from fmatch_cli.errors import UsageError

SRC = os.path.join(REPO, "src", "fmatch_cli")


def test_every_field_has_a_comment_and_docs_list_every_key():
    notes = S.field_comments()
    assert set(notes) == set(S.keys()) and all(notes.values())
    text = open(os.path.join(REPO, "docs", "cli.md"), encoding="utf-8").read()
    body = re.search(r"<!-- settings tables: begin -->\n(.*)<!-- settings tables: end -->", text, re.S).group(1)
    assert body == S.markdown_tables(), "docs/cli.md's settings tables are stale: regenerate them (docs/cli.md says how)"


def test_replace_checks_keys_and_types_and_leaves_the_defaults():
    s = S.Settings().replace(**{"refine.start": 20, "tta.confident": None, "partial.anchored_zoom": [10, 50],
                                "refine.feature_weight": 3})
    assert (s.refine.start, s.tta.confident, s.partial.anchored_zoom, s.refine.feature_weight) == (20, None, [10, 50], 3.0)
    assert S.DEFAULTS.refine.start == 40 and S.DEFAULTS.tta.confident == 0.5
    for bad in ({"refine.bogus": 1}, {"bogus.start": 1}, {"refine.start": "many"}, {"refine.start": 2.5},
                {"refine.both_ways": 1}, {"refine.start": None}):
        with pytest.raises(UsageError):
            S.Settings().replace(**bad)


def test_parse_assignments_reads_toml_values():
    got = S.parse_assignments(["a.b=1", "c.d=true", "e.f=all", "g.h=[20, 100]", "i.j=none", "k.l=0.5"])
    assert got == {"a.b": 1, "c.d": True, "e.f": "all", "g.h": [20, 100], "i.j": None, "k.l": 0.5}
    with pytest.raises(UsageError):
        S.parse_assignments(["refine.start"])


def test_toml_round_trip(tmp_path):
    s = S.Settings().replace(**{"refine.step": 60, "tta.confident": None, "tta.far_scope": "all"})
    path = tmp_path / "s.toml"
    path.write_text(s.to_toml(comments=True))
    assert S.with_values(S.DEFAULTS, S.read_config(str(path))) == s


def test_conflicts_name_the_settings_that_cannot_take_effect():
    d = S.DEFAULTS
    assert S.usage_conflicts(d, set()) == []
    assert "tta.scope" in S.usage_conflicts(d, {"tta.scope"}, tta="auto")[0]
    assert S.usage_conflicts(d, {"tta.scope"}, tta=5) == []
    assert "refine.start" in S.usage_conflicts(d, {"refine.start"}, method="zoomout")[0]
    assert "axiomatic.k_final" in S.usage_conflicts(d, {"axiomatic.k_final"})[0]
    off = d.replace(**{"partial.rigid": False, "partial.anchored": True})
    assert "partial.anchored" in S.usage_conflicts(off, {"partial.rigid", "partial.anchored"})[0]


def test_no_tuned_constant_outside_settings():
    """Module-level UPPER_CASE numbers in the matcher's modules are gone: the values live in
    settings.py (names, formats, file limits and exit codes may stay where they are used)."""
    matcher_modules = [os.path.join(folder, f) for folder in ("matching", "fmaps", "geometry")
                       for f in os.listdir(os.path.join(SRC, folder)) if f.endswith(".py")]
    definitions = {os.path.join("geometry", "pose.py"): {"SIGNS", "CANDIDATES"}}  # the frames' axis signs
    found = []
    for rel in matcher_modules:
        tree = ast.parse(open(os.path.join(SRC, rel), encoding="utf-8").read())
        for node in tree.body:
            if isinstance(node, ast.Assign) and isinstance(node.value, (ast.Constant, ast.Tuple, ast.Dict)):
                names = [t.id for t in node.targets if isinstance(t, ast.Name)]
                numbers = [c for c in ast.walk(node.value) if isinstance(c, ast.Constant)
                           and isinstance(c.value, (int, float)) and not isinstance(c.value, bool)]
                if names and numbers and all(n.isupper() for n in names) and \
                        not set(names) <= definitions.get(rel, set()):
                    found.append(f"{rel}: {', '.join(names)}")
    assert not found, found
