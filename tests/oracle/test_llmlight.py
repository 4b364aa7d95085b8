"""LLMLight's evaluation protocol: C2T's ``llmlight`` protocol against LLMLight's own code.

``c2t_env.oracle.llmlight_cityflow`` is a transcription of LLMLight's env loop, agents and metric
code driving CityFlow; it reproduces LLMLight's Table 2 (``REFERENCE.md`` section 4) to the
printed digit on Jinan 1 FixedTime and Hangzhou 1 MaxPressure, and to within one unit of the
last digit elsewhere except Jinan 1 MaxPressure's ATT (282.58 s against a printed 281.58 s).
"""

from __future__ import annotations

import pytest

from c2t_env.engine import Engine
from c2t_env.metrics import network_metrics
from c2t_env.oracle import LLMLIGHT_TABLE2, llmlight_cityflow
from c2t_env.protocols import get_protocol, run_protocol
from c2t_env.scenarios import get_scenario


def _c2t(flow: str, controller: str) -> dict[str, float]:
    protocol = get_protocol("llmlight")
    engine = Engine(get_scenario(flow), timing=protocol.timing, lane_change=protocol.lane_change)
    recorder = protocol.recorder(engine)
    run_protocol(engine, protocol.controller(controller), protocol, 3600, recorder)
    return network_metrics(engine, recorder)


@pytest.mark.data
@pytest.mark.slow
@pytest.mark.parametrize("controller", ["fixedtime", "maxpressure"])
@pytest.mark.parametrize("flow", ["jinan_1", "hangzhou_1"])
def test_the_llmlight_protocol_is_llmlights_code_on_cityflow(cityflow, data_dir, flow, controller):
    replay = llmlight_cityflow(flow, controller)
    ours = _c2t(flow, controller)
    published = dict(zip(("llm_att", "aql", "awt"), LLMLIGHT_TABLE2[flow, controller], strict=True))
    for key in ("llm_att", "aql", "awt"):
        # lane changing is the only source of difference (CityFlow schedules changes in memory
        # order): measured, the two agree to 0.01 on all four runs
        assert ours[key] == pytest.approx(replay[key], rel=0.005), key
        assert replay[key] == pytest.approx(published[key], rel=0.005), key
