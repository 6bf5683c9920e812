"""Drives a running wmunit server from Python grpcio, with stubs generated from the .proto by
grpcio-tools at run time, plus the standard health and reflection clients.

    python tests/python/grpc_client_test.py --server 127.0.0.1:50051 --proto-dir proto
    python tests/python/grpc_client_test.py --server localhost:50051 --proto-dir proto \
        --tls-ca ca.pem --token-file token.txt        # a server with TLS and bearer tokens

Exits non-zero on the first failed check; prints one line per check and a final
"N passed, 0 failed" line.
"""

import argparse
import importlib
import sys
import tempfile

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import (
    ProtoReflectionDescriptorDatabase,
)
from grpc_tools import protoc

PASSED = []


def check(name, cond, detail=""):
    if not cond:
        print(f"FAILED: {name} {detail}", flush=True)
        sys.exit(1)
    PASSED.append(name)
    print(f"ok: {name}", flush=True)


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


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--server", required=True, help="host:port")
    ap.add_argument("--proto-dir", required=True)
    ap.add_argument("--tls-ca", help="PEM CA of the server's certificate: connect over TLS")
    ap.add_argument("--token-file", help="send this file's bearer token with every call")
    args = ap.parse_args()

    if args.tls_ca:
        with open(args.tls_ca, "rb") as f:
            tls = grpc.ssl_channel_credentials(root_certificates=f.read())
        creds = tls
        if args.token_file:
            with open(args.token_file) as f:
                # The first line that is not blank or a `#` comment, as the Rust client reads it.
                token = next(l.strip() for l in f if l.strip() and not l.lstrip().startswith("#"))
            creds = grpc.composite_channel_credentials(tls, grpc.access_token_call_credentials(token))
        channel = grpc.secure_channel(args.server, creds)
    else:
        channel = grpc.insecure_channel(args.server)
    grpc.channel_ready_future(channel).result(timeout=30)

    if args.tls_ca and args.token_file:
        # The same TLS channel without the token: health stays open, the model does not.
        bare = grpc.secure_channel(args.server, tls)
        r = health_pb2_grpc.HealthStub(bare).Check(health_pb2.HealthCheckRequest(), timeout=10)
        check("health answers without a token", r.status == health_pb2.HealthCheckResponse.SERVING)
        bare_services = ProtoReflectionDescriptorDatabase(bare).get_services()
        check("reflection answers without a token", "wmunit.v1.WorldModel" in bare_services)

    # Health: the standard service, for the whole server and for ours.
    health = health_pb2_grpc.HealthStub(channel)
    for service in ["", "wmunit.v1.WorldModel"]:
        r = health.Check(health_pb2.HealthCheckRequest(service=service), timeout=10)
        check(f"health `{service}` SERVING", r.status == health_pb2.HealthCheckResponse.SERVING)

    # Reflection (v1alpha, what grpcio's client speaks): services and a method, no .proto needed.
    db = ProtoReflectionDescriptorDatabase(channel)
    services = db.get_services()
    check("reflection lists wmunit.v1.WorldModel", "wmunit.v1.WorldModel" in services, str(services))
    fd = db.FindFileContainingSymbol("wmunit.v1.WorldModel")
    check("reflection serves world_model.proto", fd.name == "wmunit/v1/world_model.proto", fd.name)

    with tempfile.TemporaryDirectory() as out:
        pb, pb_grpc = generate_stubs(args.proto_dir, out)
        stub = pb_grpc.WorldModelStub(channel)

        if args.tls_ca and args.token_file:
            try:
                pb_grpc.WorldModelStub(bare).GetModelInfo(pb.GetModelInfoRequest(), timeout=10)
                check("a call without a token is refused", False, "was answered")
            except grpc.RpcError as err:
                check(
                    "a call without a token is UNAUTHENTICATED",
                    err.code() == grpc.StatusCode.UNAUTHENTICATED,
                    f"{err.code()} {err.details()}",
                )

        info = stub.GetModelInfo(pb.GetModelInfoRequest(), timeout=10)
        check("GetModelInfo", info.width > 0 and info.height > 0 and len(info.embodiments) > 0)
        e = info.embodiments[0]

        def request(chunks, seed):
            n = chunks * info.horizon * e.action_dim
            return pb.RolloutRequest(
                observation=pb.Image(
                    raw=pb.RawImage(
                        height=info.height,
                        width=info.width,
                        rgb8=bytes((i * 7) % 256 for i in range(info.width * info.height * 3)),
                    )
                ),
                embodiment_name=e.name,
                state=[0.0] * e.state_dim,
                actions=pb.FloatTensor(
                    shape=[chunks, info.horizon, e.action_dim],
                    data=[0.01 * (i % 13) for i in range(n)],
                ),
                chunks=chunks,
                steps=1,
                seed=seed,
                frame_encoding=pb.FRAME_ENCODING_RAW_RGB8,
            )

        chunks = list(stub.Rollout(request(2, 5), timeout=60))
        check("Rollout streams 2 chunks", len(chunks) == 2, str(len(chunks)))
        check("chunks in order", [c.index for c in chunks] == [0, 1])
        frame_bytes = info.width * info.height * 3
        check(
            "frames are raw RGB8 of the model's size",
            all(len(f) == frame_bytes for c in chunks for f in c.frames)
            and all(len(c.frames) == info.frames_per_chunk for c in chunks),
        )
        again = list(stub.Rollout(request(2, 5), timeout=60))
        check(
            "same seed, same frames",
            [list(c.frames) for c in again] == [list(c.frames) for c in chunks],
        )

        try:
            list(stub.Rollout(request(0, 5), timeout=30))
            check("chunks = 0 refused", False, "was accepted")
        except grpc.RpcError as err:
            check(
                "chunks = 0 is INVALID_ARGUMENT naming the field",
                err.code() == grpc.StatusCode.INVALID_ARGUMENT and err.details().startswith("chunks"),
                f"{err.code()} {err.details()}",
            )

        enc = stub.EncodeActions(
            pb.EncodeActionsRequest(
                embodiment_id=e.id,
                state=[0.0] * e.state_dim,
                actions=pb.FloatTensor(
                    shape=[info.horizon, e.action_dim], data=[0.02] * (info.horizon * e.action_dim)
                ),
            ),
            timeout=30,
        )
        check(
            "EncodeActions shapes",
            list(enc.features.shape) == [info.unit_queries, info.unit_dim]
            and list(enc.indices.shape) == [info.unit_queries, info.code_levels],
        )

        m = stub.GetMetrics(pb.GetMetricsRequest(), timeout=10)
        check("GetMetrics counts the rollouts", m.rollouts_completed >= 2, str(m.rollouts_completed))

    print(f"grpcio: {len(PASSED)} passed, 0 failed", flush=True)


if __name__ == "__main__":
    main()
