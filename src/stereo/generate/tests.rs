use super::*;
use crate::stereo::baseline;

fn plan(seed: u64) -> Plan {
    Plan::new(PlanParts {
        arm: Arm::irb140(),
        tools: ToolModel::NAMES
            .iter()
            .map(|n| ToolModel::by_name(n).unwrap())
            .collect(),
        cameras: default_rig(),
        depth_mm: (900.0, 1700.0),
        table_z: 0.0,
        cuboid: None,
        distractors: 2,
        lighting: LightingRange::default(),
        noise: 1.5,
        seed,
    })
    .expect("the default rig is a valid plan")
}

#[test]
fn labels_project_within_half_a_pixel_of_the_drawn_tip() {
    let plan = plan(1);
    let mut worst: f64 = 0.0;
    for i in 0..150 {
        let config = plan.configuration(i).unwrap();
        for (k, cam) in plan.cameras.iter().enumerate() {
            let label = cam.project(&config.pose.tip).unwrap();
            assert!(cam.in_image(label), "sample {i}: tip outside camera {k}");
            let drawn = plan.drawn_tip(&config, k).unwrap();
            let err = (label[0] - drawn[0]).hypot(label[1] - drawn[1]);
            worst = worst.max(err);
        }
    }
    assert!(worst < 0.5, "worst label error {worst} px");
}

/// Every kept configuration meets every rule, checked independently of the sampler's tests:
/// the tip in the cuboid, links apart by dense point sampling, nothing below the table, and
/// from the rendered depth buffers: no pixel of the tool's exposed half under or over the arm.
#[test]
fn kept_samples_meet_every_sampling_rule() {
    let plan = plan(2);
    let mut total = Rejections::default();
    for i in 0..40 {
        let c = plan.configuration(i).unwrap();
        total.add(&c.rejections);
        let pose = &c.pose;
        assert!(plan.cuboid.contains(&pose.tip), "sample {i}");
        for cap in pose.arm.iter().skip(2).chain(&pose.tool) {
            for s in 0..=20 {
                let p = cap.a + (cap.b - cap.a) * (s as f64 / 20.0);
                assert!(
                    p.z - cap.radius >= plan.table_z,
                    "sample {i} under the table"
                );
            }
        }
        // Points of the tool's exposed half against every link, densely.
        let model = &plan.tools[c.tool];
        for s in 0..=50 {
            let p = pose.tip - pose.axis * (model.length_mm * 0.5 * s as f64 / 50.0);
            for link in &pose.arm {
                for t in 0..=50 {
                    let q = link.a + (link.b - link.a) * (t as f64 / 50.0);
                    assert!(
                        (p - q).norm() > link.radius,
                        "sample {i}: the tool in a link"
                    );
                }
            }
        }
        for (k, cam) in plan.cameras.iter().enumerate() {
            let arm = render::draw(cam, &pose.arm);
            let tool = render::draw(cam, &pose.tool);
            let mut overlap = 0;
            for px in 0..arm.depth.len() {
                if arm.material[px].is_none() || tool.material[px].is_none() {
                    continue;
                }
                let (x, y) = (px as u32 % cam.width, px as u32 / cam.width);
                let p = cam.ray(x as f64 + 0.5, y as f64 + 0.5) * tool.depth[px] as f64;
                let base = cam.to_camera(&(pose.tip - pose.axis * model.length_mm));
                let along = (p - base).dot(&cam.direction_to_camera(&pose.axis));
                if along > model.length_mm * 0.5 + 2.0 {
                    overlap += 1;
                }
            }
            assert_eq!(
                overlap, 0,
                "sample {i}, camera {k}: the arm overlaps the tool"
            );
        }
    }
    // The rules reject something, and the counts add up.
    assert_eq!(total.kept, 40);
    assert!(total.outside_cuboid > 0, "{total:?}");
    assert!(total.draws() > 40);
}

#[test]
fn robot_removal_matches_the_scene_without_the_arm() {
    use rayon::prelude::*;
    let plan = plan(3);
    let views: Vec<(usize, String, f64, f64)> = (0..60)
        .into_par_iter()
        .flat_map_iter(|i| {
            let s = plan.sample(i, &[]).unwrap();
            s.views
                .iter()
                .map(|v| (i, v.camera.clone(), v.mask_iou, v.removal_error))
                .collect::<Vec<_>>()
        })
        .collect();
    for (i, camera, iou, error) in &views {
        // Camouflage (the robot's shaded side on a background of its colour) is what the
        // faint differences and the hole filling are for: every view, not only most.
        assert!(*iou >= 0.95, "sample {i} {camera}: mask IoU {iou}");
        assert!(*error < 3.0, "sample {i} {camera}: removal error {error}");
    }
    let mean = views.iter().map(|v| v.2).sum::<f64>() / views.len() as f64;
    assert!(mean >= 0.99, "mean mask IoU {mean}");
}

#[test]
fn triangulation_recovers_the_tip_from_labels_and_near_it_from_the_detector() {
    let plan = plan(4);
    let p: Vec<_> = plan.cameras.iter().map(Camera::projection_matrix).collect();
    let mut detected = Vec::new();
    for i in 0..16 {
        let s = plan.sample(i, &[]).unwrap();
        let uv: Vec<[f64; 2]> = s.views.iter().map(|v| v.pixel).collect();
        let x = baseline::triangulate(&p, &uv).unwrap();
        assert!((x - Vector3::from(s.tip_mm)).norm() < 1e-6, "sample {i}");
        let found: Option<Vec<[f64; 2]>> = (0..2)
            .map(|k| {
                baseline::detect_tip(
                    s.picture(k, PictureKind::RobotFree),
                    s.picture(k, PictureKind::Background),
                    &s.views[k].robot_mask,
                    12,
                )
            })
            .collect();
        if let Some(uv) = found {
            let x = baseline::triangulate(&p, &uv).unwrap();
            detected.push((x - Vector3::from(s.tip_mm)).norm());
        }
    }
    assert!(detected.len() >= 14, "{detected:?}");
    let median = {
        let mut d = detected.clone();
        d.sort_by(f64::total_cmp);
        d[d.len() / 2]
    };
    assert!(median < 10.0, "detector errors {detected:?}");
}

#[test]
fn bad_plans_name_the_field() {
    let mut parts = PlanParts {
        arm: Arm::irb140(),
        tools: vec![ToolModel::by_name("screwdriver").unwrap()],
        cameras: default_rig(),
        depth_mm: (900.0, 1700.0),
        table_z: 0.0,
        cuboid: Some(Cuboid {
            min_mm: [3000.0, 3000.0, 100.0],
            max_mm: [3100.0, 3100.0, 200.0],
        }),
        distractors: 0,
        lighting: LightingRange::default(),
        noise: 0.0,
        seed: 0,
    };
    let field = |p: &PlanParts| match Plan::new(p.clone()) {
        Err(StereoError::Invalid { field, .. }) => field,
        Ok(_) => "accepted".into(),
    };
    assert_eq!(field(&parts), "cuboid");
    parts.cuboid = None;
    parts.cameras[1] = Camera::looking_at(
        "right",
        (640, 480),
        (620.0, 620.0, 320.0, 240.0),
        [1700.0, 350.0, 900.0],
        [3000.0, 350.0, 900.0],
        [0.0, 0.0, 1.0],
        "cameras[1]",
    )
    .unwrap();
    assert_eq!(field(&parts), "cameras");
}
