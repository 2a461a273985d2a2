"""What a cell integrator does first: generate a Python client from proto/ with grpcio-tools
and drive ursa's main flows with it. Run by tests/python_client.rs against a live server:

    python3 tests/python/integrator.py --grpc 127.0.0.1:50051 --proto proto [--models]

Every step checks what it gets back; the first failure exits non-zero with its message.
"""

import argparse
import math
import os
import queue
import struct
import sys
import tempfile
import zlib


def generate(proto_dir, out):
    """Python stubs of every proto file, as `python -m grpc_tools.protoc` writes them."""
    from grpc_tools import protoc

    files = sorted(
        os.path.join("ursa/v1", f)
        for f in os.listdir(os.path.join(proto_dir, "ursa/v1"))
        if f.endswith(".proto")
    )
    rc = protoc.main(
        ["protoc", f"-I{proto_dir}", f"--python_out={out}", f"--grpc_python_out={out}", *files]
    )
    if rc != 0:
        sys.exit(f"protoc failed ({rc})")
    sys.path.insert(0, out)


def png(width, height, rgb):
    """A PNG of one colour with a diagonal stripe (no imaging library needed)."""
    rows = b""
    for y in range(height):
        row = bytearray([0])
        for x in range(width):
            row += bytes(rgb) if abs(x - y) > 2 else b"\xff\xff\xff"
        rows += bytes(row)

    def chunk(kind, data):
        body = kind + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body))

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(rows))
        + chunk(b"IEND", b"")
    )


def check(condition, message):
    if not condition:
        sys.exit(f"FAILED: {message}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--grpc", required=True)
    ap.add_argument("--proto", required=True)
    ap.add_argument("--models", action="store_true", help="the server has the default models")
    args = ap.parse_args()
    out = tempfile.mkdtemp(prefix="ursa-stubs-")
    generate(args.proto, out)

    import grpc
    from ursa.v1 import clustering_pb2, clustering_pb2_grpc
    from ursa.v1 import datasets_pb2, datasets_pb2_grpc
    from ursa.v1 import images_pb2, images_pb2_grpc
    from ursa.v1 import job_kinds_pb2, jobs_pb2, jobs_pb2_grpc, learning_pb2
    from ursa.v1 import models_pb2, models_pb2_grpc
    from ursa.v1 import sorting_pb2, sorting_pb2_grpc
    from ursa.v1 import views_pb2, views_pb2_grpc

    channel = grpc.insecure_channel(args.grpc)
    grpc.channel_ready_future(channel).result(timeout=10)

    # A dataset of two separated groups, clustered by K-means.
    datasets = datasets_pb2_grpc.DatasetServiceStub(channel)
    rows = [datasets_pb2.Row(values=[g * 10.0 + i * 0.1, 1.0]) for g in range(2) for i in range(10)]
    ds = datasets.CreateDataset(
        datasets_pb2.CreateDatasetRequest(
            name="two groups", features=rows, labels=["a"] * 10 + ["b"] * 10
        )
    )
    check(ds.n_items == 20 and ds.has_labels, f"dataset {ds}")
    clusterings = clustering_pb2_grpc.ClusteringServiceStub(channel)
    run = clusterings.CreateClustering(
        clustering_pb2.CreateClusteringRequest(
            dataset_id=ds.id, algorithm=clustering_pb2.CLUSTERING_ALGORITHM_KMEANS, k=2
        )
    )
    check(run.metrics.nmi > 0.999, f"K-means separates the groups: {run.metrics}")
    check(len(run.assignments) == 20, "one assignment per row")
    try:
        clusterings.CreateClustering(
            clustering_pb2.CreateClusteringRequest(
                dataset_id=ds.id, algorithm=clustering_pb2.CLUSTERING_ALGORITHM_KMEANS, k=0
            )
        )
        check(False, "k = 0 is refused")
    except grpc.RpcError as e:
        check(e.code() == grpc.StatusCode.INVALID_ARGUMENT, f"k = 0: {e.code()}")
        check(e.details().startswith("k"), f"the error names the field: {e.details()}")

    # The same clustering as a background job: typed parameters in, typed events and result
    # out; a bad parameter is refused naming its field under the kind's message.
    jobs = jobs_pb2_grpc.JobServiceStub(channel)
    params = job_kinds_pb2.JobParams(
        clustering=clustering_pb2.CreateClusteringRequest(
            dataset_id=ds.id,
            algorithm=clustering_pb2.CLUSTERING_ALGORITHM_AGGLOMERATIVE,
            k=2,
            params=clustering_pb2.ClusteringParams(linkage=clustering_pb2.LINKAGE_AVERAGE),
        )
    )
    queued = jobs.CreateJob(jobs_pb2.CreateJobRequest(params=params))
    check(queued.kind == jobs_pb2.JOB_KIND_CLUSTERING, f"kind from the oneof: {queued.kind}")
    events = list(jobs.WatchJob(jobs_pb2.WatchJobRequest(id=queued.id)))
    last = events[-1]
    check(last.WhichOneof("data") == "status", f"the stream ends on a status: {last}")
    check(last.status.status == jobs_pb2.JOB_STATUS_FINISHED, f"finished: {last.status}")
    made = last.status.result.clustering.clustering_id
    check(clusterings.GetClustering(clustering_pb2.GetClusteringRequest(id=made)).k == 2, made)
    shown = jobs.GetJob(jobs_pb2.GetJobRequest(id=queued.id))
    check(
        shown.params.clustering.params.linkage == clustering_pb2.LINKAGE_AVERAGE
        and shown.result.clustering.metrics.nmi > 0.999,
        f"typed parameters and result: {shown}",
    )
    try:
        params.clustering.k = 0
        jobs.CreateJob(jobs_pb2.CreateJobRequest(params=params))
        check(False, "k = 0 is refused")
    except grpc.RpcError as e:
        check(e.code() == grpc.StatusCode.INVALID_ARGUMENT, f"k = 0: {e.code()}")
        check(e.details().startswith("params.clustering.k"), f"names the field: {e.details()}")

    # Pictures uploaded by client stream: a header, then one message per picture.
    image_sets = images_pb2_grpc.ImageSetServiceStub(channel)
    colours = {"red": (200, 30, 30), "blue": (30, 40, 200)}

    def upload():
        yield images_pb2.UploadImagesRequest(header=images_pb2.UploadHeader(name="objects"))
        for name, rgb in colours.items():
            for view in range(3):
                metadata = images_pb2.ImageMetadata(
                    object_id=f"{name}-{view % 2}",
                    label=name,
                    view=images_pb2.View(
                        angles=images_pb2.Angles(theta_deg=30.0 * view, phi_deg=20.0)
                    ),
                )
                yield images_pb2.UploadImagesRequest(
                    image=images_pb2.ImageUpload(
                        file_name=f"{name}-{view}.png",
                        data=png(48, 48, rgb),
                        metadata=metadata,
                    )
                )

    image_set = image_sets.UploadImages(upload())
    check(image_set.n_images == 6, f"six pictures stored: {image_set}")

    # The model registry, typed.
    models = models_pb2_grpc.ModelServiceStub(channel).ListModels(models_pb2.ListModelsRequest())
    if args.models:
        lite0 = [m for m in models.models if m.name == "efficientnet-lite0"]
        check(lite0 and lite0[0].config.input.width == 224, f"lite0's config: {models}")
        # A sorting session: the bin of each physical object.
        session = sorting_pb2_grpc.SortingServiceStub(channel).Sort(
            sorting_pb2.SortRequest(
                image_set_id=image_set.id,
                bins=2,
                method=sorting_pb2.SORT_METHOD_MVEC_PICTURES,
                models=["efficientnet-lite0"],
                seed=3,
            )
        )
        check(len(session.objects) == 4, f"four objects sorted: {session.objects}")
        bins = {o.object_id: o.bin for o in session.objects}
        check(bins["red-0"] == bins["red-1"] != bins["blue-0"] == bins["blue-1"], f"bins {bins}")
        # The chapter 5 evaluation as a job with two dmvc configurations, typed (the variant
        # enum, the optional retraining): its report has one dmvc row for each.
        runs = job_kinds_pb2.DmvcRuns(
            runs=[
                job_kinds_pb2.DmvcRun(variant=clustering_pb2.DMVC_VARIANT_VIEWS, retrain=True),
                job_kinds_pb2.DmvcRun(),
            ]
        )
        evaluation = jobs.CreateJob(
            jobs_pb2.CreateJobRequest(
                params=job_kinds_pb2.JobParams(
                    evaluation=job_kinds_pb2.EvaluationRequest(
                        image_set_id=image_set.id,
                        models=["efficientnet-lite0", "efficientnet-lite1"],
                        problems=5,
                        draws=20,
                        repeats=1,
                        seed=2,
                        dmvc=runs,
                    )
                )
            )
        )
        list(jobs.WatchJob(jobs_pb2.WatchJobRequest(id=evaluation.id)))
        done = jobs.GetJob(jobs_pb2.GetJobRequest(id=evaluation.id))
        check(done.status == jobs_pb2.JOB_STATUS_FINISHED, f"evaluation finished: {done}")
        check(done.params.evaluation.dmvc == runs, f"the configurations as stored: {done.params}")
        dmvc = [r.algorithm for r in done.result.evaluation.rows if r.protocol == "dmvc-pictures"]
        check(dmvc == ["dmvc views-retrain", "dmvc mvnet"], f"one row each: {dmvc}")

    # A trajectory job on the simulator, watched to its end.
    trajectories = jobs_pb2_grpc.TrajectoryServiceStub(channel)
    job = trajectories.StartTrajectory(
        jobs_pb2.StartTrajectoryRequest(
            request=learning_pb2.TrajectoryRequest(
                robot=learning_pb2.ROBOT_IRB140,
                positioning=learning_pb2.PositioningTask(target_mm=[400.0, 100.0, 300.0]),
                learner=learning_pb2.LearnerSettings(seed=1),
            )
        )
    )
    logged = sum(
        e.WhichOneof("data") == "iteration"
        for e in trajectories.WatchTrajectory(jobs_pb2.WatchJobRequest(id=job.id))
    )
    done = trajectories.GetTrajectory(jobs_pb2.GetJobRequest(id=job.id))
    check(done.status == jobs_pb2.JOB_STATUS_FINISHED, f"finished: {done.status}")
    check(done.outcome.converged, f"converged: {done.outcome}")
    check(len(done.iterations) == logged > 0, f"{len(done.iterations)} iterations, {logged} logged")

    # A Drive session in which this client is the cell: three joints moving the tool 10 mm
    # per degree each, the sensor reading the distance to a target the learner never sees.
    target = (50.0, -30.0, 20.0)
    joints = [0.0, 0.0, 0.0]

    def reading():
        return math.dist([10.0 * q for q in joints], target)

    start_distance = reading()

    answers = queue.Queue()
    answers.put(
        jobs_pb2.CellMessage(
            start=learning_pb2.LearnerSettings(seed=2, samples=30, max_iterations=20)
        )
    )

    def cell_messages():
        while True:
            m = answers.get()
            if m is None:
                return
            yield m

    iterations, outcome = 0, None
    for message in trajectories.Drive(cell_messages()):
        which = message.WhichOneof("message")
        if which == "command":
            if message.command.reset:
                joints[:] = [0.0, 0.0, 0.0]
                r = 0.0
            else:
                joints[:] = list(message.command.command_deg)
                r = reading()
            answers.put(
                jobs_pb2.CellMessage(state=jobs_pb2.CellState(joints_deg=joints, reading=r))
            )
        elif which == "iteration":
            check(message.iteration.iteration == iterations, "iterations in order")
            iterations += 1
        elif which == "outcome":
            outcome = message.outcome
            answers.put(None)
    check(outcome is not None and iterations > 0, f"{iterations} iterations and an outcome")
    check(
        outcome.final_distance_mm < start_distance,
        f"the cell came closer: {outcome.final_distance_mm:.2f} mm from {start_distance:.2f}",
    )

    # View scores: no scorer trained on this server, so a named one is NOT_FOUND.
    views = views_pb2_grpc.ViewServiceStub(channel)
    check(len(views.ListScorers(views_pb2.ListViewScorersRequest()).scorers) == 0, "no scorers")
    try:
        views.Score(
            views_pb2.ScoreViewsRequest(
                scorer="nobody",
                reference_image=png(32, 32, (10, 200, 10)),
                candidates=[views_pb2.CameraAngles(theta_deg=10.0, phi_deg=30.0)],
            )
        )
        check(False, "an unknown scorer is refused")
    except grpc.RpcError as e:
        check(e.code() == grpc.StatusCode.NOT_FOUND, f"unknown scorer: {e.code()} {e.details()}")

    print(
        f"ok: dataset, clustering (nmi {run.metrics.nmi:.3f}), "
        f"a typed clustering job ({len(events)} events), stream upload, "
        f"{'sorting, a dmvc evaluation job, ' if args.models else ''}trajectory job ({len(done.iterations)} iterations), "
        f"Drive ({iterations} iterations, {start_distance:.1f} -> "
        f"{outcome.final_distance_mm:.2f} mm), view scores"
    )


if __name__ == "__main__":
    main()
