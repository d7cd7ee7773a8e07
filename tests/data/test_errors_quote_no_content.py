"""A reader's error says what is wrong with a file and where, never what the file holds.

The messages travel: a ServerApp's error goes into results.json and the log its submitter streams, a
robot's into the reply the server records. A file whose first line is a secret must not come back.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest
import torch

from mtf_grasp_app.data.categories import read_categories_csv, read_cornell_z_txt
from mtf_grasp_app.data.cornell import read_rectangles
from mtf_grasp_app.data.images import depth_from_pointcloud
from mtf_grasp_app.data.jacquard import read_jacquard_grasps
from mtf_grasp_app.errors import ConfigError
from mtf_grasp_app.grasp.checkpoint import load_model, load_torch_file

SECRET = "TOPSECRET-7f3a"

PCD_HEADER = ("# .PCD v.7 - Point Cloud Data file format\nVERSION .7\nFIELDS x y z rgb index\nSIZE 4 4 4 4 4\n"
              "TYPE F F F F U\nCOUNT 1 1 1 1 1\nWIDTH 1\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 1\nDATA ascii\n")

#: (file name, content, reader): each file is malformed only by the secret it holds
CASES: list[tuple[str, str, Callable[[Path], object]]] = [
    ("header.csv", f"{SECRET},category\npcd0100,tools\n", read_categories_csv),
    ("fields.csv", f"sample_id,category\npcd0100,tools,{SECRET}\n", read_categories_csv),
    ("category.csv", f"sample_id,category\npcd0100,tools\npcd0101,{SECRET}\n", read_categories_csv),
    ("duplicate.csv", f"sample_id,category\n{SECRET},tools\n{SECRET},tools\n", read_categories_csv),
    ("z-short.txt", f"{SECRET}\n", read_cornell_z_txt),
    ("z-image.txt", f"{SECRET} 0 shoe 2\n", read_cornell_z_txt),
    ("z-object.txt", f"0100 {SECRET} shoe 2\n", read_cornell_z_txt),
    ("pcd0100cpos.txt", f"{SECRET}\n", read_rectangles),
    ("pcd0101cpos.txt", f"1.0 {SECRET}\n", read_rectangles),
    ("0_abc_grasps.txt", f"1;2;3;4;{SECRET}\n", read_jacquard_grasps),
    ("0_abd_grasps.txt", f"{SECRET}\n", read_jacquard_grasps),
    ("a_grasps.cornell.txt", f"{SECRET} {SECRET}\n", read_rectangles),  # a robot's own folder: Cornell's reader
    ("pcd0102.txt", PCD_HEADER.replace("FIELDS x y z rgb index", f"FIELDS x y z {SECRET}"), depth_from_pointcloud),
    ("pcd0103.txt", PCD_HEADER + f"0 0 700 {SECRET} 0\n", depth_from_pointcloud),
    ("model.pt", f"{SECRET}\n", load_model),
]


@pytest.mark.parametrize(("name", "content", "reader"), CASES, ids=[case[0] for case in CASES])
def test_a_malformed_file_is_refused_without_quoting_it(tmp_path: Path, name: str, content: str,
                                                        reader: Callable[[Path], object]):
    path = tmp_path / name
    path.write_text(content)
    with pytest.raises(ValueError) as caught:
        reader(path)
    message = str(caught.value)
    assert str(path) in message  # it still names the file
    assert SECRET not in message and SECRET.lower() not in message.lower()


def test_a_non_utf8_byte_is_not_quoted(tmp_path: Path):
    path = tmp_path / "latin1.csv"
    path.write_bytes(b"sample_id,category\npcd0100,caf\xe9\n")
    with pytest.raises(ValueError) as caught:
        read_categories_csv(path)
    assert "0xe9" not in str(caught.value) and "\\xe9" not in str(caught.value)


@pytest.mark.parametrize("field", ["model", "standardise_input", "pickle"])
def test_a_model_file_is_refused_without_quoting_what_it_holds(tmp_path: Path, field: str):
    path = tmp_path / "model.pt"
    payload: dict[str, object] = {"format": 1, "model": "ggcnn", "image_size": 96, "crop_size": None,
                                  "state_dict": {}}
    if field == "pickle":
        path.write_bytes(b"\x80\x02" + SECRET.encode())  # a pickle protocol header, then junk
    else:
        payload[field] = SECRET
        torch.save(payload, path)
    for read in (load_model, lambda file: load_torch_file(file, "model file")):
        try:
            read(path)
        except ValueError as error:
            assert str(path) in str(error) and SECRET not in str(error)
        else:
            assert read is not load_model, "load_model accepted a malformed model file"


def test_the_server_preflight_does_not_echo_a_categories_file(tmp_path: Path, tiny_synthetic: Path):
    """The case of a categories file whose first line is a secret, through the ServerApp's own pre-flight."""
    from mtf_grasp_app import server_app
    from mtf_grasp_app.federation.run import server_test_set

    categories = tmp_path / "categories.csv"
    categories.write_text(f"{SECRET} the operator's password\npcd0100,tools\n")
    settings = server_app.preflight_settings({"data-dir": str(tiny_synthetic), "categories": str(categories),
                                              "output-dir": str(tmp_path / "outputs"), "image-size": 32})
    with pytest.raises((ConfigError, ValueError)) as caught:
        server_test_set(settings)
    assert str(categories) in str(caught.value) and SECRET not in str(caught.value)
