"""The upstream-agent pattern: a Matterport3DSimulator-style `state` each step, its navigable
locations turned into candidates, one `step` per action.

    python examples/upstream_agent.py --server HOST:PORT --episodes R2R_val_unseen.json \\
        --connectivity data/r2r/connectivity [--limit 3]

With Matterport3DSimulator installed, `make_sim` would return ``MatterSim.Simulator()``; here
it returns a stand-in with the same surface (``newEpisode``, ``getState``, ``makeAction`` and
states with ``scanId``, ``location``, ``heading``, ``elevation``, ``navigableLocations``)
built on grvln.r2r, so the loop below is the one an upstream agent runs. Observations go by
reference (the server's ``--features`` store); pass features=... from your own
ResNet TSV (grvln.r2r.FeatureTsv) to send them by value.
"""

from __future__ import annotations

import argparse
import math
from types import SimpleNamespace

import grvln
from grvln.r2r import Connectivity, closest_view, load_r2r, navigable


def candidates_from_state(state) -> list[grvln.Candidate]:
    """Each navigable location (the first is where the agent stands) as a candidate: its
    relative heading and elevation, and the view it lies in."""
    out = []
    for loc in state.navigableLocations[1:]:
        view = closest_view(state.heading + loc.rel_heading, state.elevation + loc.rel_elevation)
        out.append(grvln.Candidate(view, loc.rel_heading, loc.rel_elevation, loc.viewpointId))
    return out


class StandInSimulator:
    """The part of MatterSim.Simulator an R2R agent uses, on the bundled graphs."""

    def __init__(self, connectivity: Connectivity) -> None:
        self.conn = connectivity

    def newEpisode(self, scan: str, viewpoint: str, heading: float, elevation: float) -> None:  # noqa: N802
        self.scan, self.graph = scan, self.conn[scan]
        self.at = self.graph.index_of(viewpoint)
        self.heading, self.elevation = heading % (2 * math.pi), elevation

    def getState(self):  # noqa: N802
        here = SimpleNamespace(viewpointId=self.graph.viewpoints[self.at].id, rel_heading=0.0, rel_elevation=0.0)
        locs = [
            SimpleNamespace(viewpointId=n.viewpoint_id, rel_heading=n.heading, rel_elevation=n.elevation, index=n.index)
            for n in navigable(self.graph, self.at, self.heading)
        ]
        return SimpleNamespace(
            scanId=self.scan,
            location=here,
            heading=self.heading,
            elevation=self.elevation,
            navigableLocations=[here, *locs],
        )

    def makeAction(self, index: int, heading: float, elevation: float) -> None:  # noqa: N802
        state = self.getState()
        if index > 0:  # move to that navigable location, facing it
            loc = state.navigableLocations[index]
            self.heading = (self.heading + loc.rel_heading) % (2 * math.pi)
            self.at = loc.index
        self.heading = (self.heading + heading) % (2 * math.pi)
        self.elevation = 0.0


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--server", default="127.0.0.1:50051")
    p.add_argument("--episodes", required=True)
    p.add_argument("--connectivity", required=True)
    p.add_argument("--limit", type=int, default=3)
    args = p.parse_args()
    episodes = load_r2r(args.episodes)[: args.limit]
    sim = StandInSimulator(Connectivity.load_dir(args.connectivity, {e.scan for e in episodes}))
    with grvln.Navigator(args.server) as nav:
        for episode in episodes:
            sim.newEpisode(episode.scan, episode.start, episode.heading, 0.0)
            path = [episode.start]
            with nav.start_episode(episode.instruction) as ep:
                for _ in range(15):
                    state = sim.getState()
                    result = ep.step(
                        heading=state.heading,
                        elevation=state.elevation,
                        candidates=candidates_from_state(state),
                        viewpoint=(state.scanId, state.location.viewpointId),
                    )
                    if result.stop:
                        break
                    sim.makeAction(result.action + 1, 0.0, 0.0)  # +1: location 0 is "stay"
                    path.append(result.action_viewpoint_id)
            print(f"{episode.instr_id}: {len(path) - 1} moves, {' -> '.join(v[:6] for v in path)}")


if __name__ == "__main__":
    main()
