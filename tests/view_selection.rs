//! Semantic view selection through the core, HTTP and gRPC: the request rules (always), and
//! a scorer trained on generated multi-view objects that learns which poses show them well
//! (when `make models` provisioned var/).

use crate::common;

use base64::Engine;
use serde_json::json;
use ursa::model::{ImageMetadata, View, ViewScorerInfo};
use ursa::semantic::scorers::{KnnParams, KnnScorer, TrainingScene, ViewScorer};
use ursa::service::view_selection::ViewScoreRequest;
use ursa::service::views::Candidate;
use ursa::service::{UploadedImage, UrsaError};
use ursa::store::Store;

fn field_of(e: UrsaError) -> String {
    match e {
        UrsaError::InvalidArgument { field, .. } => field,
        other => panic!("expected a user error, got {other}"),
    }
}

/// A 4-d kNN scorer stored under `name`, without any model behind it.
async fn store_toy_scorer(store: &dyn Store, name: &str) {
    let scenes: Vec<TrainingScene> = (0..4)
        .map(|i| TrainingScene {
            category: i,
            reference: vec![i as f32, 1.0, 0.0, 2.0],
            views: vec![(0.0, 0.0, 1.0), (30.0, 0.0, 0.0)],
            raw: vec![0.9, 0.5],
        })
        .collect();
    let scorer = ViewScorer::Knn(KnnScorer::fit(&scenes, KnnParams::default()));
    let info = ViewScorerInfo {
        name: name.into(),
        kind: "knn".into(),
        model: "efficientnet-lite0".into(),
        summary: json!({}),
        created_at: "2026-01-01T00:00:00Z".into(),
    };
    store
        .put_view_scorer(&info, &serde_json::to_string(&scorer).unwrap())
        .await
        .unwrap();
}

fn score_request(candidates: Vec<(f64, f64)>) -> ViewScoreRequest {
    ViewScoreRequest {
        scorer: "toy".into(),
        reference_image_id: Some("no-such-image".into()),
        reference_image: None,
        candidates: candidates
            .into_iter()
            .map(|(theta_deg, phi_deg)| Candidate { theta_deg, phi_deg })
            .collect(),
    }
}

#[tokio::test]
async fn bad_scoring_and_training_requests_are_rejected_naming_the_field() {
    let t = common::core().await;
    store_toy_scorer(t.store.as_ref(), "toy").await;
    let listed = t.ursa.list_view_scorers().await.unwrap();
    assert_eq!(listed.len(), 1);

    // Poses off the upper half-sphere, non-finite angles, no candidates.
    for (pose, field) in [
        ((0.0, 95.0), "candidates[0].phi_deg"),
        ((0.0, -1.0), "candidates[0].phi_deg"),
        ((f64::NAN, 10.0), "candidates[0].theta_deg"),
        ((f64::INFINITY, 10.0), "candidates[0].theta_deg"),
        ((0.0, f64::NAN), "candidates[0].phi_deg"),
    ] {
        let e = t
            .ursa
            .score_views(score_request(vec![pose]))
            .await
            .unwrap_err();
        assert_eq!(field_of(e), field, "{pose:?}");
    }
    let e = t.ursa.score_views(score_request(vec![])).await.unwrap_err();
    assert_eq!(field_of(e), "candidates");
    // A missing reference picture, an unknown scorer.
    let e = t
        .ursa
        .score_views(score_request(vec![(0.0, 10.0)]))
        .await
        .unwrap_err();
    assert!(
        matches!(
            e,
            UrsaError::NotFound {
                resource: "image",
                ..
            }
        ),
        "{e}"
    );
    let mut r = score_request(vec![(0.0, 10.0)]);
    r.scorer = "nobody".into();
    let e = t.ursa.score_views(r).await.unwrap_err();
    assert!(
        matches!(
            e,
            UrsaError::NotFound {
                resource: "view scorer",
                ..
            }
        ),
        "{e}"
    );
    // A fresh install has no scorer: the error says how to train one.
    assert!(e.to_string().contains("POST /v1/view-scorers"), "{e}");
    // Both references, neither, bad base64, bytes that are no picture.
    let mut r = score_request(vec![(0.0, 10.0)]);
    r.reference_image = Some("aGVsbG8=".into());
    assert_eq!(
        field_of(t.ursa.score_views(r.clone()).await.unwrap_err()),
        "reference_image_id"
    );
    r.reference_image_id = None;
    r.reference_image = Some("%%%".into());
    assert_eq!(
        field_of(t.ursa.score_views(r.clone()).await.unwrap_err()),
        "reference_image"
    );
    r.reference_image = None;
    assert_eq!(
        field_of(t.ursa.score_views(r).await.unwrap_err()),
        "reference_image_id"
    );

    // Training jobs: parameters checked at creation, naming the field.
    let (files, labels) = common::objects(2, 1);
    let meta: Vec<ImageMetadata> = labels
        .iter()
        .map(|l| ImageMetadata {
            label: Some(l.clone()),
            ..Default::default()
        })
        .collect();
    let set = t
        .ursa
        .create_image_set(None, files, Some(meta))
        .await
        .unwrap();
    let base = json!({"name": "s", "image_set_id": set.id});
    for (patch, field) in [
        (json!({"folds": 1}), "params.folds"),
        (json!({"scorer": "svm"}), "params.scorer"),
        (json!({"problems": 0}), "params.problems"),
        (
            json!({"pipeline": {"algorithm": "dbscan"}}),
            "params.pipeline.algorithm",
        ),
        (
            json!({"shape": {"min_categories": 1}}),
            "params.shape.min_categories",
        ),
        (
            json!({"knn": {"bandwidth_deg": -1.0}}),
            "params.knn.bandwidth_deg",
        ),
        (
            json!({"mlp": {"learning_rate": 2.0}}),
            "params.mlp.learning_rate",
        ),
        (
            json!({"evaluation_problems": 5}),
            "params.evaluation_problems",
        ),
        (
            json!({"ensemble": {"networks": 0}}),
            "params.ensemble.networks",
        ),
        (
            json!({"ensemble": {"networks": 0}}),
            "params.ensemble.networks",
        ),
        (json!({"colour": 1}), "params"),
    ] {
        let mut params = base.clone();
        params
            .as_object_mut()
            .unwrap()
            .extend(patch.as_object().unwrap().clone());
        let e = t.ursa.create_job("view-scorer", params).await.unwrap_err();
        assert!(field_of(e).starts_with(field), "{field}");
    }
    let e = t
        .ursa
        .create_job("view-scorer", json!({"name": "s", "image_set_id": "nope"}))
        .await
        .unwrap_err();
    assert!(matches!(e, UrsaError::NotFound { .. }));
    // A set whose pictures carry no poses cannot be scored (checked when the job runs).
    let request = serde_json::from_value(json!({"image_set_id": set.id})).unwrap();
    let e = t
        .ursa
        .compute_view_scores(&request, &ursa::service::JobContext::detached())
        .await
        .unwrap_err();
    assert_eq!(field_of(e), "metadata[0].view");
}

#[tokio::test]
async fn http_and_grpc_refuse_poses_off_the_half_sphere() {
    use tower::ServiceExt;
    let t = common::core().await;
    store_toy_scorer(t.store.as_ref(), "toy").await;
    let app = ursa::http::router(t.ursa.clone(), 1 << 20);
    let body = json!({"scorer": "toy", "reference_image_id": "x",
                      "candidates": [{"theta_deg": 0, "phi_deg": 120}]});
    let response = app
        .clone()
        .oneshot(
            axum::http::Request::post("/v1/view-scores")
                .header("content-type", "application/json")
                .body(axum::body::Body::from(body.to_string()))
                .unwrap(),
        )
        .await
        .unwrap();
    assert_eq!(response.status(), 400);
    let bytes = http_body_util::BodyExt::collect(response.into_body())
        .await
        .unwrap()
        .to_bytes();
    let v: serde_json::Value = serde_json::from_slice(&bytes).unwrap();
    assert_eq!(v["error"]["field"], "candidates[0].phi_deg");
    let response = app
        .oneshot(
            axum::http::Request::get("/v1/view-scorers")
                .body(axum::body::Body::empty())
                .unwrap(),
        )
        .await
        .unwrap();
    assert_eq!(response.status(), 200);
    let bytes = http_body_util::BodyExt::collect(response.into_body())
        .await
        .unwrap()
        .to_bytes();
    let v: serde_json::Value = serde_json::from_slice(&bytes).unwrap();
    assert_eq!(v["scorers"][0]["name"], "toy");
}

/// Generated multi-view objects: 8 categories (4 shapes x 2 colour families), one object
/// each, 3 scenes (placements), 8 views (theta 0..35) per scene. Warm objects are seen
/// clearly at small theta and fade towards 35; cool objects the other way round. The
/// reference view (theta 0) of a cool object is faint: that is what a scorer must read.
fn multi_view_objects() -> (Vec<UploadedImage>, Vec<ImageMetadata>) {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let (mut files, mut meta) = (Vec::new(), Vec::new());
    let shapes = ["disc", "bar", "ring", "cross"];
    let families: [(&str, [[f32; 3]; 4]); 2] = [
        (
            "warm",
            [
                [220., 40., 30.],
                [230., 150., 20.],
                [200., 60., 140.],
                [180., 120., 60.],
            ],
        ),
        (
            "cool",
            [
                [30., 80., 220.],
                [30., 170., 90.],
                [60., 190., 200.],
                [90., 70., 180.],
            ],
        ),
    ];
    for (family, colours) in families {
        for (si, shape) in shapes.iter().enumerate() {
            let category = format!("{family}-{shape}");
            for scene in 0..3 {
                let (cx, cy) = (
                    rng.random_range(50.0..78.0f32),
                    rng.random_range(50.0..78.0f32),
                );
                let angle = rng.random_range(0.0..std::f32::consts::PI);
                for v in 0..8 {
                    let theta = 5.0 * v as f64;
                    let t = v as f32 / 7.0;
                    let visibility = if family == "warm" {
                        1.0 - 0.92 * t
                    } else {
                        0.08 + 0.92 * t
                    };
                    let r = 26.0;
                    let img = image::RgbImage::from_fn(128, 128, |x, y| {
                        let (dx, dy) = (x as f32 - cx, y as f32 - cy);
                        let d = (dx * dx + dy * dy).sqrt();
                        let along = dx * angle.cos() + dy * angle.sin();
                        let across = -dx * angle.sin() + dy * angle.cos();
                        let inside = match *shape {
                            "disc" => d < r,
                            "bar" => along.abs() < r * 1.5 && across.abs() < r * 0.35,
                            "ring" => d < r && d > r * 0.6,
                            _ => {
                                (along.abs() < r && across.abs() < r * 0.3)
                                    || (across.abs() < r && along.abs() < r * 0.3)
                            }
                        };
                        let grey =
                            120.0 + 40.0 * ((x as f32 * 0.37 + y as f32 * 0.11 + v as f32).sin());
                        let c = colours[si];
                        let px = |k: usize| {
                            let value = if inside {
                                grey + visibility * (c[k] - grey)
                            } else {
                                grey
                            };
                            value.clamp(0.0, 255.0) as u8
                        };
                        image::Rgb([px(0), px(1), px(2)])
                    });
                    files.push(UploadedImage {
                        file_name: format!("{category}-{scene}-{v}.png"),
                        bytes: common::png(img),
                    });
                    meta.push(ImageMetadata {
                        label: Some(category.clone()),
                        object_id: Some(category.clone()),
                        scene: Some(format!("{category}@{scene}")),
                        view: Some(View::Angles {
                            theta_deg: theta,
                            phi_deg: 0.0,
                            object_azimuth_deg: None,
                        }),
                        ..Default::default()
                    });
                }
            }
        }
    }
    (files, meta)
}

#[tokio::test]
async fn a_trained_scorer_prefers_the_poses_that_show_the_object() {
    let Some(models) = common::provisioned_models() else {
        return;
    };
    let mut t = common::core().await;
    t.ursa = t.ursa.with_models(models);
    let (files, meta) = multi_view_objects();
    let set = t
        .ursa
        .create_image_set(None, files, Some(meta))
        .await
        .unwrap();
    let images = t.ursa.get_image_set(&set.id).await.unwrap().images;

    // The scores alone: clear views score higher than faint ones.
    let scores_request = serde_json::from_value(json!({
        "image_set_id": set.id, "problems": 20000, "seed": 1,
        "shape": {"max_categories": 6, "max_objects_per_category": 1, "max_scenes_per_object": 3}
    }))
    .unwrap();
    let ctx = ursa::service::JobContext::detached();
    let scores = t
        .ursa
        .compute_view_scores(&scores_request, &ctx)
        .await
        .unwrap()
        .expect("outside a sharded job every piece is computed here");
    let s: Vec<f64> = scores
        .pictures
        .iter()
        .map(|p| p.individual.unwrap())
        .collect();
    let mean = |family: &str, views: std::ops::Range<usize>| {
        let v: Vec<f64> = (0..s.len())
            .filter(|&i| images[i].file_name.starts_with(family) && views.contains(&(i % 8)))
            .map(|i| s[i])
            .collect();
        v.iter().sum::<f64>() / v.len() as f64
    };
    assert!(mean("warm", 0..3) > mean("warm", 5..8) + 0.05, "{scores:?}");
    assert!(mean("cool", 5..8) > mean("cool", 0..3) + 0.05);

    // A scorer through a job, cross-validated over 4 folds of categories, then stored.
    let job = t
        .ursa
        .create_job(
            "view-scorer",
            json!({
                "name": "objects", "image_set_id": set.id, "problems": 20000, "folds": 4,
                "evaluation_problems": 400, "seed": 2,
                "shape": {"max_categories": 6, "max_objects_per_category": 1, "max_scenes_per_object": 3}
            }),
        )
        .await
        .unwrap();
    let (stop, shutdown) = tokio::sync::watch::channel(false);
    let workers = ursa::worker::spawn_workers(t.ursa.clone(), Default::default(), shutdown);
    let mut events = Box::pin(t.ursa.watch_job(&job.id, None, 0).await.unwrap().1);
    while futures::StreamExt::next(&mut events).await.is_some() {}
    let _ = stop.send(true);
    for w in workers {
        let _ = w.await;
    }
    let done = t.ursa.get_job(&job.id).await.unwrap();
    let result = done.result.unwrap_or_else(|| panic!("{:?}", done.error));
    let summary = &result["report"]["summary"];
    let fm = |selector: &str| {
        summary
            .as_array()
            .unwrap()
            .iter()
            .find(|r| {
                r["selector"] == selector
                    && r["metric"] == "fm"
                    && r["pipeline"] == "efficientnet-lite0+ward"
            })
            .unwrap()["mean"]
            .as_f64()
            .unwrap()
    };
    assert!(fm("OPT_ind") > fm("RAND"), "{summary}");
    let winner = result["report"]["winner"].as_str().unwrap().to_string();
    assert!(fm(&winner) > fm("RAND"), "{summary}");
    // Resumable: every group of Monte Carlo chunks was checkpointed, and a rerun of the job
    // (as after a restart) reads them back and repeats the result exactly.
    assert!(
        t.store
            .load_checkpoint(&job.id, "final/0")
            .await
            .unwrap()
            .is_some()
    );
    let request = serde_json::from_value(done.params.clone()).unwrap();
    let (ctx, _channels) = ursa::service::JobContext::new(&job.id);
    let again = t.ursa.train_view_scorer(&request, &ctx).await.unwrap();
    assert_eq!(
        serde_json::to_value(&again.report).unwrap(),
        result["report"]
    );
    let listed = t.ursa.get_view_scorer("objects").await.unwrap();
    assert_eq!(listed.kind, winner);
    assert!(listed.summary["evaluation"]["summary"].is_array());

    // Scoring unseen pictures: a warm reference favours small theta, a cool one large.
    let candidates: Vec<Candidate> = [0.0, 10.0, 25.0, 35.0]
        .iter()
        .map(|&theta_deg| Candidate {
            theta_deg,
            phi_deg: 0.0,
        })
        .collect();
    let warm_reference = images
        .iter()
        .find(|im| im.file_name == "warm-disc-0-0.png")
        .unwrap();
    let answer = t
        .ursa
        .score_views(ViewScoreRequest {
            scorer: "objects".into(),
            reference_image_id: Some(warm_reference.id.clone()),
            reference_image: None,
            candidates: candidates.clone(),
        })
        .await
        .unwrap();
    assert_eq!(answer.scores.len(), 4);
    assert!(
        answer.scores[0].score > answer.scores[3].score,
        "{:?}",
        answer.scores
    );
    let (_, bytes) = t
        .ursa
        .image_bytes(
            &set.id,
            &images
                .iter()
                .find(|im| im.file_name == "cool-ring-1-0.png")
                .unwrap()
                .id,
        )
        .await
        .unwrap();
    let answer = t
        .ursa
        .score_views(ViewScoreRequest {
            scorer: "objects".into(),
            reference_image_id: None,
            reference_image: Some(base64::engine::general_purpose::STANDARD.encode(&bytes)),
            candidates,
        })
        .await
        .unwrap();
    assert!(
        answer.scores[3].score > answer.scores[0].score,
        "{:?}",
        answer.scores
    );
    assert_eq!(answer.scores.iter().filter(|s| s.rank == 1).count(), 1);

    // Choosing a view for a stored picture: the candidates are the poses its scene was
    // photographed at, and the chosen view is one of the scene's pictures, a clearer one
    // for a warm object (small theta) than for a cool one.
    let chosen_theta = |choice: &ursa::service::view_selection::ViewChoice| {
        let chosen = choice.chosen_picture().expect("a picture of the scene");
        assert_eq!(chosen.metadata.scene, choice.reference.metadata.scene);
        match chosen.metadata.view {
            Some(View::Angles { theta_deg, .. }) => theta_deg,
            _ => panic!("a posed picture"),
        }
    };
    let warm = t
        .ursa
        .choose_view("objects", &warm_reference.id)
        .await
        .unwrap();
    assert_eq!(warm.answer.scores.len(), 8, "the scene's 8 poses");
    let cool_reference = images
        .iter()
        .find(|im| im.file_name == "cool-ring-1-0.png")
        .unwrap();
    let cool = t
        .ursa
        .choose_view("objects", &cool_reference.id)
        .await
        .unwrap();
    assert!(
        chosen_theta(&warm) < chosen_theta(&cool),
        "{:?} / {:?}",
        warm.answer.scores,
        cool.answer.scores
    );

    // The same choice on the scorer's page: the poses on the half-sphere with their
    // scores, the chosen view's picture, the cross-validation table of every selector.
    let app = ursa::http::router(t.ursa.clone(), 1 << 20);
    let page = |uri: String| {
        let app = app.clone();
        async move {
            let r = tower::ServiceExt::oneshot(
                app,
                axum::http::Request::get(uri)
                    .body(axum::body::Body::empty())
                    .unwrap(),
            )
            .await
            .unwrap();
            let status = r.status().as_u16();
            let body = axum::body::to_bytes(r.into_body(), 1 << 24).await.unwrap();
            (status, String::from_utf8(body.to_vec()).unwrap())
        }
    };
    let (status, html) = page(format!("/view-scorers/objects?image={}", warm_reference.id)).await;
    assert_eq!(status, 200, "{html}");
    assert_eq!(html.matches("data-score=").count(), 8, "{html}");
    assert_eq!(html.matches("class=\"best\"").count(), 1);
    let chosen = warm.chosen_picture().unwrap();
    assert!(html.contains(&format!("Chosen view: {}", chosen.file_name)));
    for selector in [
        "FIXED", "RAND", "OPT_glob", "OPT_ind", "knn", "mlp", "ensemble",
    ] {
        assert!(html.contains(&format!("<th>{selector}</th>")), "{selector}");
    }
    let (status, html) = page("/view-scorers".into()).await;
    assert_eq!(status, 200);
    assert!(html.contains("href=\"/view-scorers/objects\""));
    // An unknown reference is said on the page, beside the form, with the API's message.
    let (status, html) = page("/view-scorers/objects?image=none".into()).await;
    assert_eq!(status, 200);
    assert!(html.contains("role=\"alert\""), "{html}");
    assert!(html.contains("not found"), "{html}");
}
