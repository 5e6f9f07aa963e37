"""Facts kept in one place: the results folder's names, the TOML blocks (written by `config.to_toml`),
the paper's numbers and the float64 scope."""
import subprocess
import sys
import tomllib

import numpy as np

from smojax import config
from smojax.engine import store
from smojax.model import examples, paper
from smojax.report.design import toml_block as design_block
from smojax.report.tune import toml_block as tune_block


def test_the_folder_layout_is_the_stores(tmp_path):
    assert store.chunk_path(tmp_path, 7) == tmp_path / "chunks" / "chunk_00007.parquet"
    assert store.convergence_chunk_path(tmp_path, 2, 3) == tmp_path / "convergence" / "dt2_chunk_00003.parquet"
    d = store.chunk_dir(tmp_path)
    d.mkdir()
    for name in ("chunk_00000.parquet", "chunk_00012.parquet", "chunk_1.parquet", "notes.txt"):
        (d / name).write_text("")
    assert store.chunk_files(tmp_path) == {0: d / "chunk_00000.parquet", 12: d / "chunk_00012.parquet"}


def test_the_design_block_is_toml_at_full_precision():
    gains = dict(L1=np.array([[6.0], [1 / 3]]), L2=[[1.0]], F1=[[1.0]], F2=[[-7.0]])
    text = design_block(gains, 'place() with "poles1"')
    assert text.startswith("[observer]\nL1 = ")
    back = tomllib.loads(text)
    assert back["observer"]["L1"] == [[6.0], [1 / 3]] and back["observer"]["F2"] == [[-7.0]]
    assert back["design"]["synthesized"] == 'place() with "poles1"'  # escaped, not rewritten


def test_the_tune_block_rounds_to_six_digits_and_keeps_the_untuned_elements():
    cfg = {"observer": {"k1": [1.5, 2.5]}}
    text = tune_block({"observer.delta3": 0.0123456789, "observer.k1[1]": 3.14159265}, cfg)
    assert text.startswith("[observer]\ndelta3 = ")
    assert tomllib.loads(text) == {"observer": {"delta3": 0.0123457, "k1": [1.5, 3.14159]}}


def test_the_papers_numbers_are_read_from_one_module():
    assert config.PAPER is paper.CONFIG
    assert config.load(None).observer.rho1 == paper.CONFIG["example_6_1"]["observer"]["rho1"] == 10.0
    m = examples.EXAMPLE_6_1.matrices()
    assert np.array_equal(m["A"], paper.EXAMPLE_6_1["A"]) and np.array_equal(m["E"], paper.EXAMPLE_6_1["E"])
    r = paper.ROBOT  # mgl/J_l = 0.15·9.8·0.3/2 = 0.2205, the gravity term of (6.11)
    assert abs(r["m"] * r["g"] * r["l"] / r["J_l"] - 0.2205) < 1e-15


def test_float64_scopes_jax_and_importing_it_does_not():
    code = ("import jax.numpy as jnp; from smojax.numerics import float64\n"
            "a = jnp.zeros(1).dtype\n"
            "with float64():\n    b = jnp.zeros(1).dtype\n"
            "print(a, b, jnp.zeros(1).dtype)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["float32", "float64", "float32"]
