"""The paper's tables as package data (kdiff.paper)."""

from __future__ import annotations

import pytest

from kdiff import paper


def test_table1_has_six_rows_from_the_origin_with_both_distances():
    rows = paper.table1()
    assert [r.row for r in rows] == [1, 2, 3, 4, 5, 6]
    assert all(r.start_mm == (0.0, 0.0) for r in rows)
    assert rows[0].target_mm == (600.0, 500.0)
    assert rows[0].obstacle_mm == (350.0, 350.0)
    assert rows[0].without_new_sensor_mm == pytest.approx(824.2705)
    assert rows[0].with_new_sensor_mm == pytest.approx(809.5474)


def test_table2_has_five_rows_with_three_distances():
    rows = paper.table2()
    assert len(rows) == 5
    first = rows[0]
    assert (first.target_mm, first.obstacle_mm) == ((300.0, 400.0), (100.0, 100.0))
    assert (first.unoptimised_mm, first.gradient_mm, first.ga_mm) == pytest.approx(
        (527.3838, 507.093, 513.5699)
    )


def test_rows_3_and_4_of_table1_have_the_same_inputs_and_different_outputs():
    rows = paper.table1()
    assert paper.same_inputs_as(rows) == {4: 3}
    assert rows[2].without_new_sensor_mm != rows[3].without_new_sensor_mm
    assert paper.same_inputs_as(paper.table2()) == {}


def test_a_missing_table_is_an_error_naming_the_path(tmp_path):
    path = str(tmp_path / "absent.csv")
    with pytest.raises(FileNotFoundError, match="absent.csv"):
        paper.table1(path)


def test_a_malformed_row_is_an_error_naming_the_file_and_row(tmp_path):
    path = tmp_path / "t2.csv"
    with open(paper.TABLE2_CSV) as fh:
        lines = fh.read().splitlines()
    lines[2] = lines[2].replace("300", "three hundred", 1)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"t2.csv row 2 is malformed"):
        paper.table2(str(path))


def test_an_empty_table_is_an_error(tmp_path):
    path = tmp_path / "t1.csv"
    with open(paper.TABLE1_CSV) as fh:
        path.write_text(fh.readline())
    with pytest.raises(ValueError, match="has no rows"):
        paper.table1(str(path))
