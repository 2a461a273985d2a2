//! The `ursa` binary as a client of a live server: a folder of pictures uploaded with
//! metadata from its layout, image sets listed and shown, jobs listed, errors in one line.

use crate::common;

use serde_json::Value;

/// Runs `ursa --server SERVER --json ARGS` and parses what it prints.
fn ursa(server: &str, args: &[&str]) -> (bool, Value, String) {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_ursa"))
        .args(["--server", server, "--json"])
        .args(args)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    (
        out.status.success(),
        serde_json::from_str(&stdout).unwrap_or(Value::Null),
        stderr,
    )
}

#[tokio::test(flavor = "multi_thread")]
async fn a_folder_uploads_with_metadata_from_its_layout() {
    let dir = tempfile::tempdir().unwrap();
    let server = common::start_server(&common::serve_config(dir.path())).await;
    // `CLASS/IJ.png`: object I of CLASS, picture J (the tools' layout).
    let pictures = tempfile::tempdir().unwrap();
    for (class, seed) in [("mug", 1u8), ("cat", 2)] {
        std::fs::create_dir(pictures.path().join(class)).unwrap();
        for name in ["11", "12", "21"] {
            let img = image::RgbImage::from_fn(8, 6, |x, y| {
                image::Rgb([x as u8 * seed, y as u8, name.as_bytes()[1]])
            });
            std::fs::write(
                pictures.path().join(class).join(format!("{name}.png")),
                common::png(img),
            )
            .unwrap();
        }
    }
    let addr = server.addr();
    let folder = pictures.path().to_str().unwrap().to_string();
    let (ok, set, err) = tokio::task::spawn_blocking({
        let addr = addr.clone();
        move || {
            ursa(
                &addr,
                &[
                    "image-sets",
                    "upload",
                    &folder,
                    "--label-from-dir",
                    "--object-from-name",
                    "1",
                    "--name",
                    "desk",
                ],
            )
        }
    })
    .await
    .unwrap();
    assert!(ok, "{err}");
    assert_eq!(
        (set["name"].as_str(), set["n_images"].as_u64()),
        (Some("desk"), Some(6))
    );
    let id = set["id"].as_str().unwrap().to_string();
    let (ok, full, err) = tokio::task::spawn_blocking({
        let addr = addr.clone();
        move || ursa(&addr, &["image-sets", "show", &id])
    })
    .await
    .unwrap();
    assert!(ok, "{err}");
    let meta: Vec<(String, String, String)> = full["images"]
        .as_array()
        .unwrap()
        .iter()
        .map(|im| {
            let f = |k: &str| im[k].as_str().unwrap_or("").to_string();
            (f("file_name"), f("label"), f("object_id"))
        })
        .collect();
    // Sorted by path: cat/ before mug/; each picture named by its path from the folder
    // above the uploaded one (as a browser names a chosen folder's files), the label and
    // object id read from it by the server.
    let top = pictures.path().file_name().unwrap().to_str().unwrap();
    assert_eq!(
        meta[0],
        (format!("{top}/cat/11.png"), "cat".into(), "cat-1".into())
    );
    assert_eq!(
        meta[2],
        (format!("{top}/cat/21.png"), "cat".into(), "cat-2".into())
    );
    assert_eq!(
        meta[5],
        (format!("{top}/mug/21.png"), "mug".into(), "mug-2".into())
    );
    let (ok, jobs, err) = tokio::task::spawn_blocking({
        let addr = addr.clone();
        move || ursa(&addr, &["jobs", "list"])
    })
    .await
    .unwrap();
    assert!(ok, "{err}");
    assert!(jobs["jobs"].as_array().unwrap().is_empty());
    // A folder without pictures and an unknown job are one-line errors.
    let empty = tempfile::tempdir().unwrap();
    let empty = empty.path().to_str().unwrap().to_string();
    let (ok, _, err) = tokio::task::spawn_blocking({
        let addr = addr.clone();
        move || ursa(&addr, &["image-sets", "upload", &empty])
    })
    .await
    .unwrap();
    assert!(!ok && err.contains("no .jpg, .jpeg or .png file"), "{err}");
    let (ok, _, err) = tokio::task::spawn_blocking(move || ursa(&addr, &["jobs", "show", "nope"]))
        .await
        .unwrap();
    assert!(!ok && err.contains("404"), "{err}");
    server.shutdown().await;
}

/// `ursa trajectories learn` follows the job's learning curve line by line from its event
/// stream and ends with the outcome; `show` prints the same iterations again.
#[tokio::test(flavor = "multi_thread")]
async fn a_trajectory_is_learned_and_its_learning_curve_printed() {
    let dir = tempfile::tempdir().unwrap();
    let server = common::start_server(&common::serve_config(dir.path())).await;
    let http = server.http.clone();
    let out = tokio::task::spawn_blocking(move || {
        std::process::Command::new(env!("CARGO_BIN_EXE_ursa"))
            .args([
                "--server",
                &http,
                "trajectories",
                "learn",
                "--target-mm",
                "500,500,500",
            ])
            .args(["--samples", "40", "--max-iterations", "12", "--seed", "2"])
            .output()
            .unwrap()
    })
    .await
    .unwrap();
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let curve: Vec<&str> = text.lines().filter(|l| l.contains(" mm  cost ")).collect();
    assert!(!curve.is_empty(), "{text}");
    assert!(
        curve[0].trim_start().starts_with("0 "),
        "from the first iteration: {text}"
    );
    let last = text.lines().last().unwrap();
    assert!(last.starts_with("finished: final distance"), "{text}");
    // The job is the newest trajectory job; `show` prints the same curve.
    let id = text.split_whitespace().nth(2).unwrap().to_string();
    let (ok, view, err) = ursa(&server.http, &["trajectories", "show", &id]);
    assert!(ok, "{err}");
    assert_eq!(
        view["iterations"].as_array().unwrap().len(),
        curve.len(),
        "{text}"
    );
    server.shutdown().await;
}
