"""Ten lines: one episode against a server (python examples/episode_loop.py [HOST:PORT])."""

import sys

import numpy as np

import grvln

with grvln.Navigator(sys.argv[1] if len(sys.argv) > 1 else "127.0.0.1:50051") as nav:
    dim = nav.model_info().feature_size
    with nav.start_episode("walk past the sofa and stop at the door") as ep:
        for _ in range(15):
            panorama = np.random.default_rng(ep.steps).random((36, dim), dtype=np.float32)  # what the robot sees
            doors = [grvln.Candidate(view_index=13, heading=0.52, elevation=0.0, viewpoint_id="door")]
            result = ep.step(panorama, heading=0.0, elevation=0.0, candidates=doors)
            print(
                f"step {result.step}: p = {np.round(result.probabilities, 3)} -> {result.action_viewpoint_id or 'STOP'}"
            )
            if result.stop:
                break
