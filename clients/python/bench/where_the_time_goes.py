"""Where a Python client's CPU per step goes (the figures of README.md, "Figures").

    python clients/python/bench/where_the_time_goes.py HOST:PORT [WORLD_DIR]

against a vln-server started with --features on the benchmark's store (WORLD_DIR, default
.cache/benchmark). Prints, on this machine:
1. grvln's own Python code per step (timeit): the observation, the request, the result;
2. client CPU per step of 400 episodes x 8 steps by reference, 16 in flight: bare grpc.aio
   unary calls, the same through grvln.aio.Navigator, and one Episode stream per episode;
3. CPU of one sync unary call made after a pause of 0, 2, 10 and 30 ms (the thread runs cold);
4. a pure-Python loop after the same pauses, for scale.
"""

import asyncio
import resource
import sys
import time
import timeit
from pathlib import Path

import grpc

import grvln.aio
from grvln import _requests
from grvln._proto import navigator_pb2 as pb
from grvln._proto import navigator_pb2_grpc as pb_grpc
from grvln.r2r import Connectivity, Walker, load_r2r, scans_of
from grvln.types import StepResult

ADDR = sys.argv[1]
WORLD = Path(sys.argv[2] if len(sys.argv) > 2 else ".cache/benchmark")
REPO = Path(__file__).resolve().parents[3]
EPISODES, STEPS, CONCURRENCY = 400, 8, 16


def cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def own_code() -> None:
    episodes = load_r2r(WORLD / "R2R_val_unseen.json")[:50]
    conn = Connectivity.load_dir(REPO / "data" / "r2r" / "connectivity", scans_of(episodes))
    walker = Walker(conn, episodes[0])
    obs = walker.observe()
    kw = obs.step_kwargs()
    reply = pb.StepResponse(probabilities=[0.2] * (len(kw["candidates"]) + 1), view_probabilities=[0.0] * 36)
    parts = {
        "observe + step_kwargs": lambda: walker.observe().step_kwargs(),
        "step_request (checks + message)": lambda: _requests.step_request(
            "ep", 3, None, return_attention=False, feature_size=None, **kw
        ),
        "StepResult.from_proto": lambda: StepResult.from_proto(reply, False),
    }
    n = 5000
    total = 0.0
    for name, f in parts.items():
        us = timeit.timeit(f, number=n) / n * 1e6
        total += us
        print(f"  {name:34s} {us:6.1f} us")
    print(f"  {'own code per step':34s} {total:6.1f} us ({len(kw['candidates'])} candidates)")


async def per_step_cpu(mode: str, obs: pb.Observation, ref: tuple) -> None:
    async with grpc.aio.insecure_channel(ADDR, options=[("grpc.enable_retries", 0)]) as ch:
        stub = pb_grpc.NavigatorStub(ch)

        async def unary(i: int) -> None:
            eid = f"bench-{i}-{time.time_ns()}"
            md = (("x-episode-id", eid),)
            await stub.StartEpisode(
                pb.StartEpisodeRequest(episode_id=eid, instruction="go to the kitchen"), metadata=md
            )
            for s in range(STEPS):
                await stub.Step(pb.StepRequest(episode_id=eid, observation=obs, step=s + 1), metadata=md, timeout=30)
            await stub.EndEpisode(pb.EndEpisodeRequest(episode_id=eid), metadata=md)

        async def stream(i: int) -> None:
            call = stub.Episode()
            await call.write(pb.EpisodeRequest(start=pb.StartEpisodeRequest(instruction="go to the kitchen")))
            await call.read()
            for s in range(STEPS):
                await call.write(pb.EpisodeRequest(step=pb.StepRequest(observation=obs, step=s + 1)))
                await call.read()
            await call.done_writing()
            await call.read()

        async def navigator(i: int) -> None:
            async with await nav.start_episode("go to the kitchen") as ep:
                for _ in range(STEPS):
                    await ep.step(heading=0.1, elevation=0.0, candidates=[], viewpoint=ref)

        nav = grvln.aio.Navigator(ADDR)
        run = {"bare grpc.aio unary": unary, "grvln.aio.Navigator": navigator, "Episode stream": stream}[mode]
        gate = asyncio.Semaphore(CONCURRENCY)

        async def one(i: int) -> None:
            async with gate:
                await run(i)

        c, t = cpu(), time.perf_counter()
        await asyncio.gather(*(one(i) for i in range(EPISODES)))
        dt = time.perf_counter() - t
        await nav.close()
        steps = EPISODES * STEPS
        print(f"  {mode:22s} {steps / dt:7.0f} steps/s  {(cpu() - c) / steps * 1e6:5.0f} us CPU per step")


def cold_calls() -> None:
    with grpc.insecure_channel(ADDR) as ch:
        stub = pb_grpc.NavigatorStub(ch)
        stub.GetModelInfo(pb.GetModelInfoRequest())
        for pause in (0, 0.002, 0.01, 0.03):
            n, spent = 300, 0.0
            for _ in range(n):
                a = time.thread_time()
                stub.GetModelInfo(pb.GetModelInfoRequest(), timeout=30)
                spent += time.thread_time() - a
                if pause:
                    time.sleep(pause)
            print(f"  after {pause * 1e3:4.0f} ms: {spent / n * 1e6:6.0f} us CPU in the call")


def cold_python() -> None:
    def work() -> int:
        return sum(i * i for i in range(3000))

    for pause in (0, 0.002, 0.01, 0.03):
        n, spent = 300, 0.0
        for _ in range(n):
            a = time.thread_time()
            work()
            spent += time.thread_time() - a
            if pause:
                time.sleep(pause)
        print(f"  after {pause * 1e3:4.0f} ms: {spent / n * 1e6:6.0f} us")


def main() -> None:
    print("1. grvln's own code per step")
    own_code()
    episode = load_r2r(WORLD / "R2R_val_unseen.json")[0]
    ref = (episode.scan, episode.start)
    obs = pb.Observation(heading=0.1, elevation=0.0, viewpoint=pb.ViewpointRef(scan=ref[0], viewpoint_id=ref[1]))
    print(f"2. client CPU per step, {EPISODES} episodes x {STEPS} steps by reference, {CONCURRENCY} in flight")
    for _ in range(2):
        for mode in ("bare grpc.aio unary", "grvln.aio.Navigator", "Episode stream"):
            asyncio.run(per_step_cpu(mode, obs, ref))
    print("3. one sync unary call after a pause")
    cold_calls()
    print("4. a pure-Python loop after a pause")
    cold_python()


if __name__ == "__main__":
    main()
