"""The ground-control example flies the paper's square path over real UDP, start to finish."""

import re

from tools import gcs_demo


def test_demo_flies_the_square_and_the_tilted_hover(tiltquad_sim, capsys):
    sim = tiltquad_sim("--speed", "3", "--status-interval", "0")
    try:
        code = gcs_demo.main(["--connect", f"udpin:127.0.0.1:{sim.api_remote}", "--rtt-count", "20"])
    finally:
        sim.stop()
    out = capsys.readouterr().out
    assert code == 0, out
    assert "landed and disarmed" in out and "round trip over 20 commands" in out
    summary = out.split("summary")[1]
    finals = re.findall(r"at rest ([\d.]+) cm and ([\d.]+) deg", summary)
    assert len(finals) == 6, summary                    # V1..V5 and the rolled hover
    for cm, deg in finals:
        assert float(cm) < 3.0 and float(deg) < 1.5
