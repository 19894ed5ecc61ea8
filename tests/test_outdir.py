"""Output folders (sitelens.outdir): which existing folders may be replaced, and the message
for a path that cannot hold one."""
from __future__ import annotations

from pathlib import Path

import pytest

from sitelens.errors import InputError
from sitelens.outdir import check_out_dir, is_os_litter, work_dir


def _never_ours(_: Path) -> bool:
    return False


def test_a_folder_holding_only_a_file_browsers_litter_counts_as_empty(tmp_path):
    out = tmp_path / "mac"
    out.mkdir()
    for n in (".DS_Store", "._05.jpg", "Thumbs.db", ".nfs000123"):
        (out / n).write_bytes(b"\0")
    check_out_dir(out, _never_ours, "sitelens model")           # looks empty to its owner: replaced
    (out / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match=r"mac: exists and is not a sitelens model folder"):
        check_out_dir(out, _never_ours, "sitelens model")
    assert is_os_litter(".DS_Store") and not is_os_litter(".git") and not is_os_litter("DS_Store")


def test_a_file_in_the_output_path_is_named(tmp_path):
    (tmp_path / "a.txt").write_text("x")
    with pytest.raises(InputError, match=r"a.txt/m: cannot write a folder there \(.*a.txt is a file, not a folder\)"):
        work_dir(tmp_path / "a.txt" / "m")
    with pytest.raises(InputError, match=r"is a file, not a folder"):
        work_dir(tmp_path / "a.txt" / "deeper" / "m")


@pytest.mark.parametrize("given, cwd", [(".", "m"), ("..", "m/images")])
def test_a_folder_given_as_dot_or_dot_dot_is_replaced_beside_itself(tmp_path, monkeypatch, given, cwd):
    """`add-photos .` ended in a traceback ("has an empty name") after the whole run, and
    `add-photos ..` from the model's images/ built its copy inside the model, copying itself
    until the path was too long."""
    from sitelens.outdir import replace_dir, work_dir

    (tmp_path / "m" / "images").mkdir(parents=True)
    (tmp_path / "m" / "a.txt").write_text("old")
    monkeypatch.chdir(tmp_path / cwd)
    w = work_dir(Path(given), "add")
    assert w.parent == tmp_path and w.name.startswith(".m.add-")
    (w / "a.txt").write_text("new")
    replace_dir(w, Path(given))
    assert (tmp_path / "m" / "a.txt").read_text() == "new" and sorted(p.name for p in tmp_path.iterdir()) == ["m"]


def test_a_path_through_a_link_then_dot_dot_lies_where_the_system_puts_it(tmp_path, monkeypatch):
    """link/../site is real/site when link points to real/sub; a textual abspath made it ./site."""
    from sitelens.outdir import replace_dir, work_dir

    (tmp_path / "real" / "sub").mkdir(parents=True)
    (tmp_path / "cwd").mkdir()
    (tmp_path / "cwd" / "link").symlink_to(tmp_path / "real" / "sub")
    monkeypatch.chdir(tmp_path / "cwd")
    w = work_dir(Path("link/../site"))
    (w / "a.txt").write_text("x")
    replace_dir(w, Path("link/../site"))
    assert (tmp_path / "real" / "site" / "a.txt").is_file() and not (tmp_path / "cwd" / "site").exists()
