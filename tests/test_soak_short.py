"""Short form of tests/soak.py: three random small scenes must converge with force balance
verified or fail cleanly."""

import soak


def test_random_small_scenes(tmp_path):
    rc = soak.main(["--runs", "3", "--seed", "11", "--out", str(tmp_path / "r"),
                    "--work", str(tmp_path / "w"), "--timeout", "300", "--max-np", "1"])
    assert rc == 0
