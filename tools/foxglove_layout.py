"""Write the Foxglove layout for movexd's channels: `python tools/foxglove_layout.py [OUT]`.

Built with the Foxglove SDK's layout model (foxglove.layouts), so the file follows the format
the app imports; the result is committed as docs/foxglove/movexd-layout.json (a test checks
that it is this script's output and that every path names a real topic field).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "docs" / "foxglove" / "movexd-layout.json"


def layout_json() -> str:
    import foxglove.layouts as fl

    def plot(title: str, unit: str, series: list[tuple[str, str]]) -> fl.PlotPanel:
        return fl.PlotPanel(title=title, config=fl.PlotConfig(
            paths=[fl.PlotSeries(value=v, label=label, timestamp_method="receiveTime")
                   for v, label in series],
            y_axis_label=unit, show_legend=True, legend_display="top", is_synced=True,
            time_window_mode="sliding", following_view_width=10.0))

    def item(content: object, proportion: float = 1.0) -> fl.SplitItem:
        return fl.SplitItem(proportion=proportion, content=content)

    left = fl.SplitContainer(direction="column", items=[
        item(plot("Hip and thigh angles", "rad", [
            ("/movexd/joints.theta_l", "θl"), ("/movexd/joints.theta_r", "θr"),
            ("/movexd/thigh.phi", "φ")]), 1.2),
        item(plot("Torque", "N·m", [
            ("/movexd/torque.tau_cmd_l", "τ cmd l"), ("/movexd/torque.tau_cmd_r", "τ cmd r"),
            ("/movexd/torque.tau_meas_l", "τ meas l"),
            ("/movexd/torque.tau_meas_r", "τ meas r")]), 1.2),
        item(plot("Level of assistance", "%", [("/movexd/state.loa_percent", "LOA")]), 0.6),
        item(fl.StateTransitionsPanel(title="Mode", config=fl.StateTransitionsConfig(
            paths=[fl.StateTransitionsSeries(value="/movexd/state.mode", label="mode",
                                             timestamp_method="receiveTime")],
            is_synced=True, time_window_mode="sliding", x_axis_range=10.0)), 0.5),
    ])
    right = fl.SplitContainer(direction="column", items=[
        item(fl.TablePanel(title="Operator events", config=fl.TableConfig(
            topic_path="/movexd/events"))),
        item(fl.RawMessagesPanel(title="Faults", config=fl.RawMessagesConfig(
            topic_path="/movexd/faults"))),
        item(fl.RawMessagesPanel(title="State", config=fl.RawMessagesConfig(
            topic_path="/movexd/state"))),
    ])
    layout = fl.Layout(content=fl.SplitContainer(direction="row", items=[
        item(left, 2.0), item(right, 1.0)]))
    return json.dumps(json.loads(layout.to_json()), indent=1, ensure_ascii=False) + "\n"


def main() -> int:
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else OUT
    out.write_text(layout_json(), encoding="utf-8")
    print(f"layout -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
