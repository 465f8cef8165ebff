"""The notebook parameter contract: declared names, types, unknown names, run folders."""
from __future__ import annotations

import json

import pytest

from t2s import notebook_params as nbp
from nb_toy import write_toy_notebook

SRC = '''epochs: int = 2  # training epochs
lr: float = 1e-3  # learning rate
sensors: str = "C+L+R5"  # sensor set
topk: Optional[int] = None  # Top-K of SPMA
names: list[str] = ["a", "b"]  # a list
out_dir: str = ""  # run folder
'''


def test_parse_declared_names_types_defaults_comments():
    d = nbp.parse_parameters_source(SRC)
    assert list(d) == ["epochs", "lr", "sensors", "topk", "names", "out_dir"]
    assert d["epochs"] == {"annotation": "int", "default": 2, "comment": "training epochs"}
    assert d["topk"]["annotation"] == "Optional[int]" and d["topk"]["default"] is None
    assert d["names"]["default"] == ["a", "b"]


@pytest.mark.parametrize("bad, msg", [
    ("epochs = 2\n", "only typed assignments"),
    ("epochs: int = 2\nsteps: int = epochs * 10\n", "must be a literal"),
    ("a: int = 1\na: int = 2\n", "declared twice"),
    ("import os\n", "only typed assignments"),
    ("k: int | None = None  # x\n", "papermill cannot read"),
    ("k: int = 1  # default = 1\n", "exactly one '='"),
    ("notebook: str = 'x'  # clashes with Params.notebook\n", "reserved"),
    ("items: int = 1  # clashes with dict.items\n", "reserved"),
])
def test_parameters_cell_rejects_derived_values(bad, msg):
    with pytest.raises(ValueError, match=msg):
        nbp.parse_parameters_source(bad)


def test_validate_types_and_unknown_names():
    d = nbp.parse_parameters_source(SRC)
    p = nbp.validate(d, {"epochs": 5, "lr": 1, "topk": 2}, injected={"epochs": 1})
    assert p.epochs == 5 and p.lr == 1 and p.topk == 2 and p.sensors == "C+L+R5"
    assert p.changed() == {"epochs": 5, "lr": 1, "topk": 2}
    with pytest.raises(ValueError, match=r"'epoch' \(did you mean 'epochs'\?\)"):
        nbp.validate(d, {}, injected={"epoch": 1})
    with pytest.raises(TypeError, match="'epochs' must be int"):
        nbp.validate(d, {"epochs": "2"})
    with pytest.raises(TypeError, match="must be int"):
        nbp.validate(d, {"epochs": True})  # bool is not an int parameter
    with pytest.raises(TypeError, match=r"list\[str\]"):
        nbp.validate(d, {"names": ["a", 3]})
    with pytest.raises(TypeError, match=r"Optional\[int\]"):
        nbp.validate(d, {"topk": 1.5})


def test_load_reads_the_kernel_history_like_papermill_leaves_it(tmp_path):
    # In[] as IPython holds it after: parameters cell, papermill's injected cell, this cell
    injected = '# Parameters\nepochs = 3\nout_dir = "%s"\n' % (tmp_path / "r")
    ns = {"In": ["", SRC, injected], "epochs": 3, "lr": 1e-3, "sensors": "C+L+R5",
          "topk": None, "names": ["a", "b"], "out_dir": str(tmp_path / "r")}
    p = nbp.load(ns, "02_train")
    assert p.epochs == 3 and p.run_dir == tmp_path / "r" and p.run_dir.is_dir()
    ns["In"].append('# Parameters\nepoch = 3\n')
    ns["epoch"] = 3
    with pytest.raises(ValueError, match="did you mean 'epochs'"):
        nbp.load(ns, "02_train")


def test_load_without_history_reads_the_saved_notebook(tmp_path, monkeypatch):
    """nbval's kernel keeps no input history: declarations come from notebooks/<name>.ipynb."""
    (tmp_path / "notebooks").mkdir()
    write_toy_notebook(tmp_path / "notebooks" / "toy.ipynb")
    monkeypatch.setattr(nbp, "repo_root", lambda: tmp_path)
    p = nbp.load({"x": 3, "scale": 2.0, "fail": False, "out_dir": ""}, "toy")
    assert p.x == 3 and p.changed() == {"x": 3}
    assert p.run_dir == tmp_path / "runs" / "toy" / "x=3" and p.run_dir.is_dir()
    with pytest.raises(TypeError, match="'scale' must be float"):
        nbp.load({"scale": "big"}, "toy")
    with pytest.raises(RuntimeError, match="no parameters cell"):
        nbp.load({}, "no_such_notebook")


def test_run_dir_named_by_changed_parameters(tmp_path):
    d = nbp.parse_parameters_source(SRC + 'runs_root: str = "runs"  # where runs go\n')
    p = nbp.validate(d, {"epochs": 4, "sensors": "C+L", "runs_root": str(tmp_path)})
    assert nbp.run_dir(p, "02_train") == tmp_path / "02_train" / "epochs=4,sensors=C+L"
    p0 = nbp.validate(d, {"runs_root": str(tmp_path)})
    assert nbp.run_dir(p0, "02_train") == tmp_path / "02_train" / "default"
    # relative paths are relative to the project root, not the notebook folder
    p1 = nbp.validate(d, {"out_dir": "runs/x"})
    assert nbp.run_dir(p1, "nb") == nbp.repo_root() / "runs" / "x"


def test_slug_is_filesystem_safe_and_unique_when_cut():
    assert nbp.slug({"root": "data/a b", "x": 0.5, "s": ["L", "R5"]}) == "root=data-a-b,x=0.5,s=L+R5"
    a = nbp.slug({"k": "x" * 300})
    b = nbp.slug({"k": "x" * 299 + "y"})
    assert len(a) <= 120 and a != b


def test_write_metrics_is_json_with_params(tmp_path):
    np = pytest.importorskip("numpy")
    d = nbp.parse_parameters_source(SRC)
    p = nbp.validate(d, {"out_dir": str(tmp_path)})
    p.notebook, p.run_dir = "nb", tmp_path
    path = nbp.write_metrics(p, {"ap": np.float32(0.5), "bad": float("nan"),
                                 "arr": np.arange(3)})
    doc = json.loads(path.read_text())
    assert doc["metrics"] == {"ap": 0.5, "bad": None, "arr": [0, 1, 2]}
    assert doc["params"]["epochs"] == 2 and doc["notebook"] == "nb"
    assert nbp.read_metrics(tmp_path)["metrics"]["ap"] == 0.5
    with pytest.raises(FileNotFoundError, match="no metrics written"):
        nbp.read_metrics(tmp_path / "nothing")


def test_declared_parameters_of_a_notebook_file(tmp_path):
    nbpath = tmp_path / "toy.ipynb"
    write_toy_notebook(nbpath)
    d = nbp.declared_parameters(nbpath)
    assert list(d) == ["x", "scale", "fail", "out_dir"]


def test_papermill_unknown_parameter_fails_the_run(tmp_path):
    pm = pytest.importorskip("papermill")
    from papermill.exceptions import PapermillExecutionError
    nbpath = tmp_path / "toy.ipynb"
    write_toy_notebook(nbpath)
    with pytest.raises(PapermillExecutionError, match="did you mean 'scale'"):
        pm.execute_notebook(str(nbpath), str(tmp_path / "out.ipynb"), progress_bar=False,
                            parameters={"scal": 3.0, "out_dir": str(tmp_path / "r")})
    pm.execute_notebook(str(nbpath), str(tmp_path / "out.ipynb"), progress_bar=False,
                        parameters={"x": 4, "out_dir": str(tmp_path / "r")})
    assert nbp.read_metrics(tmp_path / "r")["metrics"]["y"] == 8.0


def test_all_project_notebooks_follow_the_contract():
    """One tagged parameters cell of typed literals, out_dir declared, no saved outputs."""
    nbs = sorted((nbp.repo_root() / "notebooks").glob("*.ipynb"))
    for path in nbs:
        d = nbp.declared_parameters(path)
        assert "out_dir" in d, path
        assert all(v["comment"] for v in d.values()), f"{path}: every parameter needs a comment"
        nb = json.loads(path.read_text())
        for c in nb["cells"]:
            if c["cell_type"] == "code":
                assert not c.get("outputs") and c.get("execution_count") is None, \
                    f"{path}: saved with outputs"
