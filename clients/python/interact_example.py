"""A closed-loop policy against a wmunit server through the Interact RPC, from Python grpcio.

The policy sees each generated chunk's last frame before it picks the next chunk: here a toy
one that nudges the body's first joint towards the brighter half of the frame (a real policy
goes in `policy`). Stubs are generated from the .proto by grpcio-tools at run time.

    pip install -r clients/python/requirements.txt
    wmunit serve --checkpoint weights/wm-unit-tabletop &
    python clients/python/interact_example.py --server 127.0.0.1:50051 --proto-dir proto \
        [--observation frame.png] [--embodiment tabletop_humanoid] [--chunks 3] [--check]

With --check it also replays the same actions through Rollout and checks that the session's
frames equal the rollout's (same observation, state, actions, steps and seed), printing one line
per check and a final "N passed, 0 failed" line (the CI test runs it so).
"""

import argparse
import importlib
import queue
import sys
import tempfile
import time

import grpc
from grpc_tools import protoc


def generate_stubs(proto_dir, out_dir):
    import grpc_tools

    include = grpc_tools.__path__[0] + "/_proto"
    rc = protoc.main(
        [
            "protoc",
            f"-I{proto_dir}",
            f"-I{include}",
            f"--python_out={out_dir}",
            f"--grpc_python_out={out_dir}",
            "wmunit/v1/world_model.proto",
        ]
    )
    if rc != 0:
        raise SystemExit(f"grpcio-tools could not compile the proto (exit {rc})")
    sys.path.insert(0, out_dir)
    return (
        importlib.import_module("wmunit.v1.world_model_pb2"),
        importlib.import_module("wmunit.v1.world_model_pb2_grpc"),
    )


def policy(frame, width, height, state, horizon, action_dim):
    """The next chunk of raw actions, [horizon * action_dim] row-major: hold the state, moving the
    first value a little towards the brighter half of `frame` (packed RGB8)."""
    left = right = 0
    row = width * 3
    for y in range(height):
        line = frame[y * row : (y + 1) * row]
        left += sum(line[: row // 2])
        right += sum(line[row // 2 :])
    step = 0.01 if right > left else -0.01
    out = []
    current = list(state[:action_dim]) + [0.0] * max(0, action_dim - len(state))
    for _ in range(horizon):
        current[0] += step
        out.extend(current)
    return out


class Session:
    """One Interact call: messages go in through a queue, replies come back in order."""

    def __init__(self, stub, opening, timeout):
        self.requests = queue.Queue()
        self.requests.put(opening)
        self.replies = stub.Interact(iter(self.requests.get, None), timeout=timeout)

    def chunk(self, message):
        self.requests.put(message)
        return next(self.replies)

    def close(self):
        """Ends the request stream; the server ends the session after the chunks it was given."""
        self.requests.put(None)
        return list(self.replies)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--server", required=True, help="host:port")
    ap.add_argument("--proto-dir", required=True)
    ap.add_argument("--observation", help="PNG of the first frame (default: a synthetic one)")
    ap.add_argument("--embodiment", help="embodiment name (default: the model's first)")
    ap.add_argument("--chunks", type=int, default=3)
    ap.add_argument("--steps", type=int, help="sampler steps (default: the checkpoint's)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--check", action="store_true", help="compare with Rollout, print checks")
    args = ap.parse_args()

    channel = grpc.insecure_channel(args.server)
    grpc.channel_ready_future(channel).result(timeout=30)
    with tempfile.TemporaryDirectory() as out:
        pb, pb_grpc = generate_stubs(args.proto_dir, out)
        stub = pb_grpc.WorldModelStub(channel)
        info = stub.GetModelInfo(pb.GetModelInfoRequest(), timeout=10)
        e = next(
            (x for x in info.embodiments if x.name == args.embodiment), info.embodiments[0]
        )
        if args.observation:
            with open(args.observation, "rb") as f:
                observation = pb.Image(encoded=f.read())
            frame = None  # the policy's first look comes from the server's first chunk
        else:
            frame = bytes((i * 7) % 256 for i in range(info.width * info.height * 3))
            observation = pb.Image(raw=pb.RawImage(height=info.height, width=info.width, rgb8=frame))
        state = [0.0] * e.state_dim
        opening = pb.SessionOpen(
            observation=observation,
            embodiment_name=e.name,
            state=state,
            seed=args.seed,
            frame_encoding=pb.FRAME_ENCODING_RAW_RGB8,
        )
        if args.steps:
            opening.steps = args.steps
        session = Session(stub, pb.InteractRequest(open=opening), timeout=300)

        frames, actions = [], []
        for k in range(args.chunks):
            seen = frame if frame is not None else bytes(info.width * info.height * 3)
            chunk = policy(seen, info.width, info.height, state, info.horizon, e.action_dim)
            t = time.monotonic()
            reply = session.chunk(
                pb.InteractRequest(
                    chunk=pb.ActionChunk(
                        actions=pb.FloatTensor(shape=[info.horizon, e.action_dim], data=chunk)
                    )
                )
            )
            ms = 1e3 * (time.monotonic() - t)
            print(
                f"chunk {reply.index}: {len(reply.frames)} frames in {ms:.0f} ms "
                f"(server {reply.timing.since_request_ms:.0f} ms, batch of {reply.timing.batch_size})",
                flush=True,
            )
            frames.append(list(reply.frames))
            actions.extend(chunk)
            frame = reply.frames[-1]
            state = chunk[-e.action_dim :]
        rest = session.close()

        if args.check:
            passed = []

            def check(name, cond, detail=""):
                if not cond:
                    print(f"FAILED: {name} {detail}", flush=True)
                    sys.exit(1)
                passed.append(name)
                print(f"ok: {name}", flush=True)

            check("the session ended with OK after its chunks", rest == [], str(len(rest)))
            check(
                "each reply holds frames_per_chunk frames of the model's size",
                all(
                    len(c) == info.frames_per_chunk
                    and all(len(f) == info.width * info.height * 3 for f in c)
                    for c in frames
                ),
            )
            rollout = pb.RolloutRequest(
                observation=observation,
                embodiment_name=e.name,
                state=[0.0] * e.state_dim,
                actions=pb.FloatTensor(
                    shape=[args.chunks, info.horizon, e.action_dim], data=actions
                ),
                chunks=args.chunks,
                seed=args.seed,
                frame_encoding=pb.FRAME_ENCODING_RAW_RGB8,
            )
            if args.steps:
                rollout.steps = args.steps
            replayed = [list(c.frames) for c in stub.Rollout(rollout, timeout=300)]
            check("the session's frames equal Rollout's with the same actions", replayed == frames)
            try:
                bad = Session(
                    stub,
                    pb.InteractRequest(chunk=pb.ActionChunk()),
                    timeout=30,
                )
                bad.close()
                check("a session opened with a chunk is refused", False, "was accepted")
            except grpc.RpcError as err:
                check(
                    "a session opened with a chunk is INVALID_ARGUMENT naming message 0",
                    err.code() == grpc.StatusCode.INVALID_ARGUMENT
                    and err.details().startswith("message 0"),
                    f"{err.code()} {err.details()}",
                )
            print(f"interact: {len(passed)} passed, 0 failed", flush=True)


if __name__ == "__main__":
    main()
