"""The suite's shared artefacts (tests/shared_artefacts.py): made once, a failed build reported
once, a change to shared data caught and blamed."""

import pytest
from shared_artefacts import SharedArtefacts, SharedBuildFailed

pytest_plugins = ["pytester"]


def test_an_artefact_is_built_once_for_every_process_of_a_run(tmp_path):
    calls = []

    def build(folder):
        calls.append(folder)
        (folder / "data.bin").write_bytes(b"x" * 10)
        return "v1"

    a, b = SharedArtefacts(tmp_path), SharedArtefacts(tmp_path)  # two test processes, one folder
    assert a.get("tiny", build) == (tmp_path / "tiny", "v1")
    assert b.get("tiny", build) == (tmp_path / "tiny", "v1")
    assert len(calls) == 1


def test_a_failed_build_is_tried_once_and_named_in_one_line_after(tmp_path):
    calls = []

    def build(folder):
        calls.append(1)
        raise RuntimeError("Ray did not start\nmore detail")

    a = SharedArtefacts(tmp_path)
    with pytest.raises(SharedBuildFailed) as first:
        a.get("tiny", build)
    assert isinstance(first.value.__cause__, RuntimeError) and first.value.shown_at is None
    with pytest.raises(SharedBuildFailed, match="'tiny' failed to build: RuntimeError: Ray did not start$") as later:
        SharedArtefacts(tmp_path).get("tiny", build)  # the other process: no second try
    assert later.value.shown_at and calls == [1]


def test_a_change_fails_the_test_it_happened_in_and_every_later_user(tmp_path):
    shared = SharedArtefacts(tmp_path)
    folder, _ = shared.get("tiny", lambda f: (f / "a.json").write_text("{}") and "v1")
    shared.check_after("t::unchanged")  # nothing changed: passes
    (folder / "b.json").write_text("{}")
    with pytest.raises(pytest.fail.Exception, match=r"tiny changed while this test ran \(b.json added\)"):
        shared.check_after("t::writer")
    with pytest.raises(pytest.fail.Exception, match=r"tiny: b.json added \(seen after t::writer\)"):
        SharedArtefacts(tmp_path).check_before(["tiny_dataset", "tmp_path"])
    SharedArtefacts(tmp_path).check_before(["tmp_path"])  # a test without shared data still runs


def test_a_shared_fixture_that_fails_shows_its_traceback_once(pytester):
    pytester.makeconftest(
        """
        import pytest
        pytest_plugins = ["shared_artefacts"]

        @pytest.fixture(scope="session")
        def tiny_dataset(shared):
            def build(folder):
                raise ValueError("no demo was accepted")
            return shared.get("tiny", build)
        """
    )
    pytester.makepyfile("def test_a(tiny_dataset): pass\ndef test_b(tiny_dataset): pass\ndef test_c(): pass\n")
    result = pytester.runpytest("-p", "no:xdist", "-p", "no:cacheprovider")
    result.assert_outcomes(passed=1, errors=2)
    out = result.stdout.str()
    assert out.count("conftest.py:7: ValueError") == 1  # one traceback
    assert "'tiny' failed to build: ValueError: no demo was accepted (traceback shown at test_" in out
