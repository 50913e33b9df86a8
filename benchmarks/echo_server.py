"""A ``qoq.v1.Scoring`` server whose ScoreStream answers every Pair at once, without scoring: the
transport ceiling of the serving benchmark (the same proto and station client, no featurizer, index
or store). ``python benchmarks/echo_server.py [--aio]`` prints its port, then serves: on grpc's
thread pool or, with ``--aio``, on grpc.aio (one event loop, as ``qoq serve`` by default). The serving
benchmark runs it on the same kind as the server it measures (``--aio`` unless ``--server-arg=--no-aio``)."""
from __future__ import annotations

import asyncio
import sys
from concurrent import futures

import grpc

from qoq.proto import ACCEPTED
from qoq.proto.qoq.v1 import qoq_pb2 as pb
from qoq.proto.qoq.v1 import qoq_pb2_grpc as pb_grpc
from qoq.server.pages import keep_freed_memory


class Echo(pb_grpc.ScoringServicer):
    def ScoreStream(self, request_iterator, context):
        context.send_initial_metadata((ACCEPTED,))  # as qoq serve: the stream is accepted
        n = 0
        for p in request_iterator:
            n += 1
            yield pb.PairScore(trajectory_id=p.trajectory_id, step=p.step, score=0.0, running_mean=0.0, n_pairs=n)


class AioEcho(pb_grpc.ScoringServicer):
    async def ScoreStream(self, request_iterator, context):
        await context.send_initial_metadata((ACCEPTED,))
        n = 0
        async for p in request_iterator:
            n += 1
            yield pb.PairScore(trajectory_id=p.trajectory_id, step=p.step, score=0.0, running_mean=0.0, n_pairs=n)


async def serve_aio() -> None:
    server = grpc.aio.server()
    pb_grpc.add_ScoringServicer_to_server(AioEcho(), server)
    port = server.add_insecure_port("127.0.0.1:0")
    await server.start()
    print(port, flush=True)
    await server.wait_for_termination()


def main() -> int:
    import argparse

    p = argparse.ArgumentParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    p.add_argument("--aio", action="store_true", help="serve on grpc.aio (default: grpc's thread pool)")
    a = p.parse_args()
    sys.setswitchinterval(0.0005)  # as qoq serve
    keep_freed_memory()
    if a.aio:
        asyncio.run(serve_aio())
        return 0
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=64))
    pb_grpc.add_ScoringServicer_to_server(Echo(), server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    print(port, flush=True)
    server.wait_for_termination()
    return 0


if __name__ == "__main__":
    sys.exit(main())
