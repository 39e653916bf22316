import json

import pytest

from pipelines.stages import StageError, Stages


def test_failed_stage_is_named_and_leaves_no_record(tmp_path):
    st = Stages(tmp_path)

    def broken():
        raise ValueError("bad store")

    with pytest.raises(StageError, match="stage 'replay x' failed: ValueError: bad store"):
        st.run("replay x", broken)
    assert not list((tmp_path / "stages").iterdir())
    assert st.run("ok", lambda a: a + 1, 1) == 2 and st.run("ok", lambda a: a + 5, 1) == 2  # recorded once


def test_a_stage_keeps_its_inputs_and_refuses_others(tmp_path):
    st = Stages(tmp_path)
    calls = []

    def fit(steps):
        calls.append(steps)
        return {"steps": steps}

    assert st.run("fit a", fit, 4, inputs={"steps": 4, "seeds": (0, 1)}) == {"steps": 4}
    record = json.loads((tmp_path / "stages" / "fit_a.json").read_text())
    assert record["inputs"] == {"steps": 4, "seeds": [0, 1]}
    assert st.run("fit a", fit, 4, inputs={"seeds": (0, 1), "steps": 4}) == {"steps": 4} and calls == [4]
    with pytest.raises(StageError, match=r"fit_a.json: stage 'fit a' was run with steps=4, this run asks steps=5"):
        st.run("fit a", fit, 5, inputs={"steps": 5, "seeds": (0, 1)})
    with pytest.raises(StageError, match=r"was run with lr=\(not set\), this run asks lr=0.1"):
        st.run("fit a", fit, 4, inputs={"steps": 4, "seeds": (0, 1), "lr": 0.1})
    assert calls == [4] and json.loads((tmp_path / "stages" / "fit_a.json").read_text()) == record
    # a record made before stages kept their inputs serves its result unchecked
    old = tmp_path / "stages" / "fit_b.json"
    old.write_text(json.dumps({"stage": "fit b", "wall_s": 1.0, "result": {"steps": 9}}))
    assert st.run("fit b", fit, 5, inputs={"steps": 5}) == {"steps": 9} and calls == [4]
