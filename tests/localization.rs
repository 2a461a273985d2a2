//! Stereo localisation datasets end to end over HTTP (issue 22): bad requests refused naming
//! their field with nothing stored, a small dataset generated as a job into an image set with
//! its labels, and its export archive read back.

use crate::common;

use serde_json::{Value, json};

async fn post(url: &str, body: &Value) -> (u16, Value) {
    let r = reqwest::Client::new()
        .post(url)
        .json(body)
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

fn camera(name: &str, y: f64, look_at: [f64; 3]) -> Value {
    json!({"name": name, "width": 320, "height": 240, "fx": 310, "fy": 310,
           "position_mm": [1700, y, 900], "look_at_mm": look_at})
}

/// The two 320 x 240 cameras the tests use.
fn rig() -> Value {
    json!([
        camera("left", -350.0, [550.0, 0.0, 350.0]),
        camera("right", 350.0, [550.0, 0.0, 350.0])
    ])
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn datasets_are_checked_generated_labelled_and_exported() {
    let dir = tempfile::tempdir().unwrap();
    let server = common::start_server(&common::serve_config(dir.path())).await;
    let url = format!("{}/v1/localization-datasets", server.http);
    let rig = rig();

    // Bad input: a 400 naming the field, and nothing stored.
    let bad = [
        (json!({"robot": "puma560"}), "robot"),
        (json!({"tools": ["hammer"]}), "tools[0]"),
        (
            json!({"cameras": [camera("left", -350.0, [550.0, 0.0, 350.0]), camera("right", 350.0, [3000.0, 350.0, 900.0])]}),
            "cameras",
        ),
        (
            json!({"cameras": rig, "cuboid": {"min_mm": [3000, 3000, 100], "max_mm": [3100, 3100, 200]}}),
            "cuboid",
        ),
        (
            json!({"cameras": rig, "depth_range_mm": [900, 1700], "cuboid": {"min_mm": [500, -50, 900], "max_mm": [600, 50, 1000]}}),
            "cuboid",
        ),
        (json!({"samples": 0}), "samples"),
        (
            json!({"cameras": [camera("only", 0.0, [550.0, 0.0, 350.0])]}),
            "cameras",
        ),
    ];
    for (body, field) in bad {
        let (status, answer) = post(&url, &body).await;
        assert_eq!(status, 400, "{body}: {answer}");
        assert_eq!(answer["error"]["field"], field, "{body}: {answer}");
    }
    let jobs = common::get_json(&format!("{}/v1/jobs", server.http)).await;
    assert_eq!(jobs["jobs"].as_array().unwrap().len(), 0, "{jobs}");
    let sets = common::get_json(&format!("{}/v1/image-sets", server.http)).await;
    assert_eq!(sets["image_sets"].as_array().unwrap().len(), 0, "{sets}");

    // A small dataset: 20 samples (two chunks), exact pixels.
    let body = json!({"name": "stereo", "cameras": rig, "samples": 20, "seed": 5,
                      "tools": ["screwdriver", "marker"], "format": "png"});
    let (status, queued) = post(&url, &body).await;
    assert_eq!(status, 202, "{queued}");
    let id = queued["id"].as_str().unwrap();
    let job = common::job_reaches(&server.http, id, "finished").await;
    let result = &job["result"];
    assert_eq!(result["samples"], 20);
    assert_eq!(result["pictures"], 200);
    assert_eq!(result["rejections"]["kept"], 20, "{result}");
    assert!(result["rejections"]["draws"].as_u64().unwrap() > 20);
    assert!(
        result["mask_iou"]["mean"].as_f64().unwrap() >= 0.95,
        "{result}"
    );
    assert!(
        result["triangulation_labels_mm"]["worst"].as_f64().unwrap() < 1e-3,
        "{result}"
    );
    let same = common::get_json(&format!("{url}/{id}")).await;
    assert_eq!(same["result"], *result);

    // The image set: ten pictures per sample, with their sample, camera and kind.
    let set_id = result["image_set_id"].as_str().unwrap();
    let set = common::get_json(&format!("{}/v1/image-sets/{set_id}", server.http)).await;
    let images = set["images"].as_array().unwrap();
    assert_eq!(images.len(), 200);
    let mut kinds = std::collections::BTreeMap::new();
    for im in images {
        assert_eq!(
            (im["width"].as_u64(), im["height"].as_u64()),
            (Some(320), Some(240))
        );
        assert!(im["sample_id"].as_u64().unwrap() < 20);
        *kinds
            .entry((
                im["camera"].as_str().unwrap().to_string(),
                im["kind"].as_str().unwrap().to_string(),
            ))
            .or_insert(0) += 1;
    }
    assert_eq!(kinds.len(), 10, "{kinds:?}");
    assert!(kinds.values().all(|&n| n == 20), "{kinds:?}");

    // The export: labels.jsonl with a line per sample, and every picture.
    let archive = reqwest::get(format!("{url}/{id}/export")).await.unwrap();
    assert_eq!(archive.status().as_u16(), 200);
    assert_eq!(archive.headers()["content-type"], "application/x-tar");
    let bytes = archive.bytes().await.unwrap();
    let labels = ursa::service::localization_export::labels_of_archive(&bytes).unwrap();
    assert_eq!(labels.len(), 20);
    let mut names = std::collections::BTreeSet::new();
    let mut tar = tar::Archive::new(&bytes[..]);
    for entry in tar.entries().unwrap() {
        names.insert(entry.unwrap().path().unwrap().to_string_lossy().to_string());
    }
    assert_eq!(
        names.len(),
        202,
        "labels.jsonl, dataset.json and 200 pictures"
    );
    // The same archive over gRPC, in chunks of at most 1 MiB; an unknown id is NOT_FOUND.
    let mut client =
        ursa::grpc::pb::localization_service_client::LocalizationServiceClient::connect(
            server.grpc.clone(),
        )
        .await
        .unwrap();
    let mut stream = client
        .get_dataset_archive(ursa::grpc::pb::GetDatasetArchiveRequest { id: id.to_string() })
        .await
        .unwrap()
        .into_inner();
    let mut over_grpc = Vec::new();
    while let Some(chunk) = stream.message().await.unwrap() {
        assert!(chunk.data.len() <= 1 << 20);
        over_grpc.extend_from_slice(&chunk.data);
    }
    assert!(over_grpc == bytes, "the gRPC archive is the HTTP archive");
    let missing = client
        .get_dataset_archive(ursa::grpc::pb::GetDatasetArchiveRequest { id: "nope".into() })
        .await
        .unwrap_err();
    assert_eq!(missing.code(), tonic::Code::NotFound);
    for (i, label) in labels.iter().enumerate() {
        assert_eq!(label.sample_id, i as u64);
        assert_eq!(label.cameras.len(), 2);
        for cam in &label.cameras {
            assert!(
                cam.pixel[0] >= 0.0
                    && cam.pixel[0] < 320.0
                    && cam.pixel[1] >= 0.0
                    && cam.pixel[1] < 240.0
            );
            assert!(cam.tip_mm[2] > 0.0, "in front of the camera");
            for file in cam.pictures.values() {
                assert!(names.contains(&format!("pictures/{file}")), "{file}");
            }
        }
    }
    // Backgrounds from an image set (photographs of a workshop, in a real cell): the
    // background pictures are crops of them; a set that does not exist is a 400.
    let (status, answer) = post(
        &url,
        &json!({"cameras": rig, "samples": 2, "backgrounds_image_set_id": "nope"}),
    )
    .await;
    assert_eq!(
        (status, answer["error"]["field"].as_str()),
        (400, Some("backgrounds_image_set_id")),
        "{answer}"
    );
    let photo = image::RgbImage::from_fn(400, 300, |x, y| {
        image::Rgb([(x / 2) as u8, (y / 2) as u8, 200])
    });
    let form = reqwest::multipart::Form::new().part(
        "image",
        reqwest::multipart::Part::bytes(common::png(photo)).file_name("workshop.png"),
    );
    let backgrounds: Value = reqwest::Client::new()
        .post(format!("{}/v1/image-sets", server.http))
        .multipart(form)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let body = json!({"cameras": rig, "samples": 2, "seed": 1, "format": "png",
                      "backgrounds_image_set_id": backgrounds["id"]});
    let (status, queued) = post(&url, &body).await;
    assert_eq!(status, 202, "{queued}");
    let done = common::job_reaches(&server.http, queued["id"].as_str().unwrap(), "finished").await;
    let set_id = done["result"]["image_set_id"].as_str().unwrap();
    let set = common::get_json(&format!("{}/v1/image-sets/{set_id}", server.http)).await;
    let background = set["images"]
        .as_array()
        .unwrap()
        .iter()
        .find(|im| im["kind"] == "background")
        .unwrap();
    let bytes = reqwest::get(format!(
        "{}/v1/image-sets/{set_id}/images/{}",
        server.http,
        background["id"].as_str().unwrap()
    ))
    .await
    .unwrap()
    .bytes()
    .await
    .unwrap();
    let picture = image::load_from_memory(&bytes).unwrap().to_rgb8();
    // The photograph's blue channel is 200 everywhere: so is the backdrop's, lit by the
    // sample's light (gain and tint), wherever no distractor lies.
    let blue: Vec<u8> = picture.pixels().map(|p| p.0[2]).collect();
    let median = {
        let mut b = blue.clone();
        b.sort();
        b[b.len() / 2]
    };
    assert!((120..=255).contains(&median), "{median}");
    assert!(
        done["result"]["mask_iou"]["mean"].as_f64().unwrap() > 0.9,
        "{done}"
    );

    // Not a dataset: 404.
    let other = reqwest::get(format!("{url}/nope/export")).await.unwrap();
    assert_eq!(other.status().as_u16(), 404);
    server.shutdown().await;
}

/// A dataset whose server stops mid-way is resumed by the next one: every sample stored once,
/// the labels whole, the same pictures as a run without the stop.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_dataset_interrupted_by_a_restart_resumes_without_loss() {
    let dir = tempfile::tempdir().unwrap();
    let config = common::serve_config(dir.path());
    let server = common::start_server(&config).await;
    let url = format!("{}/v1/localization-datasets", server.http);
    let rig = rig();
    let body =
        json!({"cameras": rig, "samples": 160, "seed": 9, "format": "png", "distractors": 1});
    let (status, queued) = post(&url, &body).await;
    assert_eq!(status, 202, "{queued}");
    let id = queued["id"].as_str().unwrap().to_string();
    // Stop once some chunks are stored, before the end.
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
    loop {
        let job = common::get_json(&format!("{url}/{id}")).await;
        assert_ne!(
            job["status"], "finished",
            "the dataset ended before the stop: make it longer"
        );
        if job["progress"].as_f64().unwrap_or(0.0) >= 0.2 {
            break;
        }
        assert!(std::time::Instant::now() < deadline, "{job}");
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    server.shutdown().await;

    let server = common::start_server(&config).await;
    let url = format!("{}/v1/localization-datasets", server.http);
    let job = common::job_reaches(&server.http, &id, "finished").await;
    let result = &job["result"];
    assert_eq!(result["rejections"]["kept"], 160, "{result}");
    let set_id = result["image_set_id"].as_str().unwrap();
    let set = common::get_json(&format!("{}/v1/image-sets/{set_id}", server.http)).await;
    let names: std::collections::BTreeSet<String> = set["images"]
        .as_array()
        .unwrap()
        .iter()
        .map(|im| im["file_name"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(
        set["images"].as_array().unwrap().len(),
        1600,
        "every picture once"
    );
    assert_eq!(names.len(), 1600);
    let bytes = reqwest::get(format!("{url}/{id}/export"))
        .await
        .unwrap()
        .bytes()
        .await
        .unwrap();
    let labels = ursa::service::localization_export::labels_of_archive(&bytes).unwrap();
    assert_eq!(labels.len(), 160);
    assert!(
        labels
            .iter()
            .enumerate()
            .all(|(i, l)| l.sample_id == i as u64)
    );

    // The same request from scratch makes the same samples (the seed and the index fix them).
    let (_, again) = post(&url, &body).await;
    let again = common::job_reaches(&server.http, again["id"].as_str().unwrap(), "finished").await;
    let bytes = reqwest::get(format!("{url}/{}/export", again["id"].as_str().unwrap()))
        .await
        .unwrap()
        .bytes()
        .await
        .unwrap();
    let fresh = ursa::service::localization_export::labels_of_archive(&bytes).unwrap();
    assert_eq!(fresh, labels);
    assert_eq!(again["result"]["rejections"], result["rejections"]);
    server.shutdown().await;
}

/// A fake cell for the capture test: the simulator renders what the real cell's cameras
/// would see at the commanded joints (it builds the same plan from the same request).
enum CellPlay {
    /// Answer every command until the stream ends.
    All,
    /// Answer up to this sample, then send a picture from a camera the rig lacks.
    WrongCameraAt(u64),
    /// Answer up to this sample, then send one camera's pictures of it and break the stream.
    BreakAt(u64),
    /// Answer up to this sample, say so, then keep the stream open and answer nothing more.
    SilentAt(u64, std::sync::mpsc::Sender<()>),
}

struct CellRun {
    started: Option<ursa::grpc::pb::CaptureStarted>,
    shot: Vec<u64>,
    finished: Option<ursa::grpc::pb::LocalizationDatasetResult>,
    status: Option<tonic::Status>,
}

async fn play_cell(grpc: &str, job_id: &str, plan: &ursa::stereo::Plan, play: CellPlay) -> CellRun {
    use ursa::grpc::pb;
    use ursa::stereo::generate::PictureKind;
    let mut client =
        pb::localization_service_client::LocalizationServiceClient::connect(grpc.to_string())
            .await
            .unwrap();
    let (tx, rx) = tokio::sync::mpsc::channel::<pb::CaptureMessage>(8);
    let message = |m| pb::CaptureMessage { message: Some(m) };
    tx.send(message(pb::capture_message::Message::Hello(
        pb::CaptureHello {
            job_id: job_id.to_string(),
        },
    )))
    .await
    .unwrap();
    let mut stream = client
        .capture(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let png = |im: &image::RgbImage| {
        let mut out = std::io::Cursor::new(Vec::new());
        im.write_to(&mut out, image::ImageFormat::Png).unwrap();
        out.into_inner()
    };
    let mut run = CellRun {
        started: None,
        shot: Vec::new(),
        finished: None,
        status: None,
    };
    loop {
        let instruction = match stream.message().await {
            Ok(Some(i)) => i.instruction.unwrap(),
            Ok(None) => break,
            Err(status) => {
                run.status = Some(status);
                break;
            }
        };
        let shoot = match instruction {
            pb::capture_instruction::Instruction::Started(s) => {
                run.started = Some(s);
                continue;
            }
            pb::capture_instruction::Instruction::Finished(r) => {
                run.finished = Some(r);
                continue;
            }
            pb::capture_instruction::Instruction::Shoot(s) => s,
        };
        run.shot.push(shoot.sample_id);
        if let CellPlay::SilentAt(s, tell) = &play
            && *s == shoot.sample_id
        {
            let _ = tell.send(());
            continue;
        }
        let config = plan.configuration(shoot.sample_id as usize).unwrap();
        assert_eq!(
            config.joints_deg, shoot.joints_deg,
            "the plan's configuration"
        );
        let sample = plan.render(&config, &[]);
        for (k, view) in sample.views.iter().enumerate() {
            let mut camera = view.camera.clone();
            match play {
                CellPlay::WrongCameraAt(s) if s == shoot.sample_id => camera = "top".into(),
                CellPlay::BreakAt(s) if s == shoot.sample_id && k == 1 => return run,
                _ => {}
            }
            let v = pb::CapturedView {
                sample_id: shoot.sample_id,
                camera,
                joints_deg: shoot.joints_deg.clone(),
                robot_tool: png(view.picture(PictureKind::RobotTool)),
                robot: png(view.picture(PictureKind::Robot)),
                background: png(view.picture(PictureKind::Background)),
                robot_background: png(view.picture(PictureKind::RobotBackground)),
            };
            if tx
                .send(message(pb::capture_message::Message::View(v)))
                .await
                .is_err()
            {
                break;
            }
        }
    }
    run
}

/// The members of a dataset's archive, by name.
fn archive_members(bytes: &[u8]) -> std::collections::BTreeMap<String, Vec<u8>> {
    use std::io::Read;
    let mut out = std::collections::BTreeMap::new();
    let mut tar = tar::Archive::new(bytes);
    for entry in tar.entries().unwrap() {
        let mut entry = entry.unwrap();
        let name = entry.path().unwrap().to_string_lossy().to_string();
        let mut data = Vec::new();
        entry.read_to_end(&mut data).unwrap();
        out.insert(name, data);
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_real_cell_captures_a_dataset_over_grpc_and_resumes_after_a_break() {
    let dir = tempfile::tempdir().unwrap();
    let server = common::start_server(&common::serve_config(dir.path())).await;
    let url = format!("{}/v1/localization-datasets", server.http);
    let rig = rig();
    // A cell photographs its own backgrounds.
    let (status, answer) = post(
        &url,
        &json!({"cameras": rig, "backend": "cell", "backgrounds_image_set_id": "x"}),
    )
    .await;
    assert_eq!(status, 400, "{answer}");
    assert_eq!(answer["error"]["field"], "backgrounds_image_set_id");

    // 20 samples: two chunks of 16 and 4.
    let body =
        json!({"cameras": rig, "samples": 20, "seed": 5, "format": "png", "backend": "cell"});
    let (status, queued) = post(&url, &body).await;
    assert_eq!(status, 202, "{queued}");
    let id = queued["id"].as_str().unwrap().to_string();
    let request: ursa::service::localization::LocalizationDatasetRequest =
        serde_json::from_value(body.clone()).unwrap();
    let plan = request.plan().unwrap();

    // A wrong answer in the second chunk: INVALID_ARGUMENT naming the field; the first
    // chunk is stored, the second is dropped.
    let first = play_cell(&server.grpc, &id, &plan, CellPlay::WrongCameraAt(18)).await;
    let started = first.started.expect("started");
    assert_eq!((started.samples, started.next_sample), (20, 0));
    assert_eq!(started.cameras, ["left", "right"]);
    assert_eq!(first.shot, (0..=18).collect::<Vec<u64>>());
    let status = first.status.expect("refused");
    assert_eq!(status.code(), tonic::Code::InvalidArgument, "{status:?}");
    assert!(status.message().contains("sample.camera"), "{status:?}");
    // A broken stream: the chunk starts again from its first sample on the next one.
    let second = play_cell(&server.grpc, &id, &plan, CellPlay::BreakAt(17)).await;
    assert_eq!(second.started.expect("started").next_sample, 16);
    assert_eq!(second.shot, [16, 17]);
    let third = play_cell(&server.grpc, &id, &plan, CellPlay::All).await;
    assert_eq!(third.started.expect("started").next_sample, 16);
    assert_eq!(third.shot, (16..20).collect::<Vec<u64>>());
    assert!(third.status.is_none(), "{:?}", third.status);
    let result = third
        .finished
        .expect("the dataset at the end of the stream");
    assert_eq!(result.samples, 20);
    assert!(result.mask_iou.is_none(), "no renderer truth for a cell");
    let job = common::job_reaches(&server.http, &id, "finished").await;
    assert_eq!(job["result"]["pictures"], 200, "{job}");
    assert!(job["result"]["mask_iou"].is_null(), "{job}");
    let labels_mm = job["result"]["triangulation_labels_mm"]["worst"]
        .as_f64()
        .unwrap();
    assert!(labels_mm < 0.01, "the labels triangulate: {job}");

    // The same request simulated (the cell's scene has no simulated distractors) gives the
    // same archive: labels, and every picture (PNG) byte for byte, robot-free ones included.
    let mut twin = body.clone();
    twin["backend"] = json!("simulated");
    twin["distractors"] = json!(0);
    let (_, twin) = post(&url, &twin).await;
    let twin_id = twin["id"].as_str().unwrap();
    common::job_reaches(&server.http, twin_id, "finished").await;
    let archive = |id: String| {
        let url = url.clone();
        async move {
            let bytes = reqwest::get(format!("{url}/{id}/export"))
                .await
                .unwrap()
                .bytes()
                .await
                .unwrap();
            archive_members(&bytes)
        }
    };
    let mut captured = archive(id.clone()).await;
    let mut simulated = archive(twin_id.to_string()).await;
    assert_eq!(captured.len(), 202);
    captured.remove("dataset.json");
    simulated.remove("dataset.json");
    assert!(
        captured == simulated,
        "the captured dataset is the simulated one"
    );
    server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cell_dataset_cancelled_while_the_cell_is_silent_stops_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let server = common::start_server(&common::serve_config(dir.path())).await;
    let url = format!("{}/v1/localization-datasets", server.http);
    let body = json!({"cameras": rig(), "samples": 4, "seed": 2, "backend": "cell"});
    let (status, queued) = post(&url, &body).await;
    assert_eq!(status, 202, "{queued}");
    let id = queued["id"].as_str().unwrap().to_string();
    let request: ursa::service::localization::LocalizationDatasetRequest =
        serde_json::from_value(body).unwrap();
    let plan = request.plan().unwrap();
    // The cell answers samples 0 and 1, then stays silent on 2 (the idle timeout is 60 s).
    let (tell, silent) = std::sync::mpsc::channel();
    let cell = {
        let (grpc, id) = (server.grpc.clone(), id.clone());
        tokio::spawn(async move { play_cell(&grpc, &id, &plan, CellPlay::SilentAt(2, tell)).await })
    };
    tokio::task::spawn_blocking(move || silent.recv_timeout(std::time::Duration::from_secs(60)))
        .await
        .unwrap()
        .expect("the cell reached sample 2");
    let asked = std::time::Instant::now();
    let (status, _) = post(&format!("{}/v1/jobs/{id}/cancel", server.http), &json!({})).await;
    assert!(status < 300, "cancel: {status}");
    common::job_reaches(&server.http, &id, "cancelled").await;
    assert!(
        asked.elapsed() < std::time::Duration::from_secs(10),
        "cancelled after {:?}, not at once",
        asked.elapsed()
    );
    let run = cell.await.unwrap();
    assert_eq!(run.shot, [0, 1, 2]);
    let status = run.status.expect("the stream ends with the reason");
    assert_eq!(status.code(), tonic::Code::Unavailable, "{status:?}");
    server.shutdown().await;
}
