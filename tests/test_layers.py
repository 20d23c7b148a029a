"""The package's layers: a module imports only from its own layer or the ones below it
(docs/method.md's layout), so that each folder can be read without those above it."""
import ast
import os

from conftest import REPO

SRC = os.path.join(REPO, "src", "fmatch_cli")
# lowest first; a module's layer is its folder, or its name for a top-level module
LAYERS = [("errors", "settings", "memory"), ("io",), ("geometry",), ("spectral",), ("nn",), ("fmaps",), ("matching",),
          ("evaluate",), ("train",), ("outputs",), ("api", "cli", "__main__", "__init__")]
RANK = {name: i for i, names in enumerate(LAYERS) for name in names}


def layer_of(module: str) -> str:
    """'geometry.rigid' -> 'geometry'; '' (the package) -> '__init__'."""
    return module.split(".")[0] if module else "__init__"


def imports(path: str, module: str):
    """(line, imported module relative to fmatch_cli) of every import of the package in a file."""
    tree = ast.parse(open(path, encoding="utf-8").read())
    package = module.split(".") if path.endswith("__init__.py") else module.split(".")[:-1]
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[:len(package) - (node.level - 1)] if node.level > 1 else package
                target = ".".join([*base, *([node.module] if node.module else [])])
            elif node.module and node.module.startswith("fmatch_cli"):
                target = node.module[len("fmatch_cli."):] if node.module != "fmatch_cli" else ""
            else:
                continue
            names = [a.name for a in node.names]
            if not node.module or target == ".".join(base if node.level else []):  # from . import x
                for n in names:
                    yield node.lineno, ".".join(filter(None, [target, n]))
            else:
                yield node.lineno, target


def test_no_module_imports_from_a_higher_layer():
    wrong = []
    for dirpath, _, files in os.walk(SRC):
        for f in files:
            if not f.endswith(".py"):
                continue
            path = os.path.join(dirpath, f)
            rel = os.path.relpath(path, SRC)[:-3].replace(os.sep, ".")
            module = rel[:-len(".__init__")] if rel.endswith(".__init__") else ("" if rel == "__init__" else rel)
            own = RANK[layer_of(module)]
            for line, target in imports(path, module):
                if RANK.get(layer_of(target), -1) > own:
                    wrong.append(f"{os.path.relpath(path, SRC)}:{line} imports {target}")
    assert not wrong, "\n".join(wrong)


def test_every_folder_and_top_level_module_has_a_layer():
    names = {f[:-3] if f.endswith(".py") else f for f in os.listdir(SRC)
             if (f.endswith(".py") or os.path.isdir(os.path.join(SRC, f))) and not f.startswith((".", "__pycache__"))}
    names -= {"models"}  # shipped weights, no code
    assert names <= set(RANK), names - set(RANK)
