//! Semantic view selection (thesis chapter 6), without I/O.
//!
//! The data is a set of pictures, each of one *scene* (an object in one pose) seen from one
//! camera pose `(theta, phi)`; every scene belongs to an object and every object to a
//! category. From it:
//!
//! - [`problems`] draws random clustering problems the way section 6.4.2 does (number of
//!   categories, categories, objects, scenes per object, one view per scene);
//! - [`small`] clusters one such problem fast, from a precomputed distance matrix of all the
//!   pictures (ward / average / complete linkage, K-means), because the scores below need
//!   hundreds of thousands of problems;
//! - [`scores`] is the Monte Carlo estimate of the individual and global semantic view scores
//!   s(I) and S(I) (eq. 6.10, 6.11), rescaled per scene to [0, 1];
//! - [`scorers`] learns to predict s(I) for a scene never seen, from the features of its
//!   reference view and the candidate angles: a nearest-neighbour transfer and a small neural
//!   network (figure 6.5 with a frozen backbone);
//! - [`selection`] evaluates view selectors (FIXED, RAND, OPT_ind, OPT_glob, learned) on
//!   problems drawn from held-out categories (Tables 6.2, 6.3), with 95% intervals.

pub mod problems;
pub mod scorers;
pub mod scores;
pub mod selection;
pub mod small;
pub mod validation;

use std::collections::HashMap;

/// Why a picture set cannot be used for view selection.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CatalogError {
    #[error("{field}: {message}")]
    Invalid {
        field: &'static str,
        message: String,
    },
}

fn invalid(field: &'static str, message: impl Into<String>) -> CatalogError {
    CatalogError::Invalid {
        field,
        message: message.into(),
    }
}

/// One picture's place in the hierarchy category > object > scene > view.
#[derive(Debug, Clone, PartialEq)]
pub struct PictureInfo {
    pub category: String,
    pub object: String,
    pub scene: String,
    pub theta_deg: f64,
    pub phi_deg: f64,
    /// Azimuth in the object's own frame, shared by its scenes, when known.
    pub object_azimuth_deg: Option<f64>,
}

/// A scene: one object in one pose, and the pictures (views) taken of it.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    pub category: usize,
    pub object: usize,
    /// Indices of its pictures in the full set (the rows of the distance matrix).
    pub pictures: Vec<usize>,
    /// The picture taken from the reference pose, when the scene has one.
    pub reference: Option<usize>,
}

/// The pictures of a set organised by category, object and scene. Picture indices are those
/// of the full set, so a catalog restricted to some categories still addresses the same
/// distance matrix and score vectors.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewCatalog {
    pub n_pictures: usize,
    /// `(theta, phi)` of every picture of the full set, degrees.
    pub angles: Vec<(f64, f64)>,
    /// Azimuth of every picture in its object's frame, where the set gives it.
    pub object_azimuths: Vec<Option<f64>>,
    pub category_names: Vec<String>,
    pub scenes: Vec<Scene>,
    /// Scenes of each object, objects of each category (indices into the vectors above).
    pub scenes_of_object: Vec<Vec<usize>>,
    pub objects_of_category: Vec<Vec<usize>>,
}

/// Angles closer than this (degrees) name the same pose.
const SAME_ANGLE_DEG: f64 = 1e-6;

impl ViewCatalog {
    /// Groups `pictures` (in set order); `reference` is the pose of every scene's reference
    /// view (COIL-100 here: theta 0, the picture at the scene's starting angle).
    pub fn new(pictures: &[PictureInfo], reference: (f64, f64)) -> Result<Self, CatalogError> {
        let mut categories: HashMap<&str, usize> = HashMap::new();
        let mut objects: HashMap<&str, (usize, usize)> = HashMap::new();
        let mut scenes: HashMap<&str, usize> = HashMap::new();
        let mut catalog = ViewCatalog {
            n_pictures: pictures.len(),
            angles: Vec::with_capacity(pictures.len()),
            object_azimuths: Vec::with_capacity(pictures.len()),
            category_names: Vec::new(),
            scenes: Vec::new(),
            scenes_of_object: Vec::new(),
            objects_of_category: Vec::new(),
        };
        for (i, p) in pictures.iter().enumerate() {
            if !(p.theta_deg.is_finite() && p.phi_deg.is_finite()) {
                return Err(invalid(
                    "view",
                    format!("picture {i}: angles must be finite"),
                ));
            }
            if p.object_azimuth_deg.is_some_and(|a| !a.is_finite()) {
                return Err(invalid(
                    "view.object_azimuth_deg",
                    format!("picture {i}: must be finite"),
                ));
            }
            catalog.angles.push((p.theta_deg, p.phi_deg));
            catalog.object_azimuths.push(p.object_azimuth_deg);
            let category = *categories.entry(&p.category).or_insert_with(|| {
                catalog.category_names.push(p.category.clone());
                catalog.objects_of_category.push(Vec::new());
                catalog.category_names.len() - 1
            });
            let (object, object_category) = *objects.entry(&p.object).or_insert_with(|| {
                catalog.scenes_of_object.push(Vec::new());
                let o = catalog.scenes_of_object.len() - 1;
                catalog.objects_of_category[category].push(o);
                (o, category)
            });
            if object_category != category {
                return Err(invalid(
                    "label",
                    format!("picture {i}: object '{}' has two categories", p.object),
                ));
            }
            let scene = *scenes.entry(&p.scene).or_insert_with(|| {
                catalog.scenes.push(Scene {
                    category,
                    object,
                    pictures: Vec::new(),
                    reference: None,
                });
                catalog.scenes_of_object[object].push(catalog.scenes.len() - 1);
                catalog.scenes.len() - 1
            });
            let s = &mut catalog.scenes[scene];
            if s.object != object {
                return Err(invalid(
                    "scene",
                    format!("picture {i}: scene '{}' shows two objects", p.scene),
                ));
            }
            s.pictures.push(i);
            if (p.theta_deg - reference.0).abs() < SAME_ANGLE_DEG
                && (p.phi_deg - reference.1).abs() < SAME_ANGLE_DEG
            {
                s.reference = Some(i);
            }
        }
        if catalog.category_names.len() < 2 {
            return Err(invalid("label", "needs pictures of at least 2 categories"));
        }
        Ok(catalog)
    }

    pub fn n_categories(&self) -> usize {
        self.category_names.len()
    }

    /// The same pictures with only the categories `keep` says yes to (objects and scenes of
    /// the others dropped; picture indices unchanged).
    pub fn restricted(&self, keep: impl Fn(usize) -> bool) -> ViewCatalog {
        let mut out = ViewCatalog {
            n_pictures: self.n_pictures,
            angles: self.angles.clone(),
            object_azimuths: self.object_azimuths.clone(),
            category_names: Vec::new(),
            scenes: Vec::new(),
            scenes_of_object: Vec::new(),
            objects_of_category: Vec::new(),
        };
        for (c, objects) in self.objects_of_category.iter().enumerate() {
            if !keep(c) {
                continue;
            }
            let category = out.category_names.len();
            out.category_names.push(self.category_names[c].clone());
            let mut kept_objects = Vec::new();
            for &o in objects {
                let object = out.scenes_of_object.len();
                let mut kept_scenes = Vec::new();
                for &s in &self.scenes_of_object[o] {
                    kept_scenes.push(out.scenes.len());
                    out.scenes.push(Scene {
                        category,
                        object,
                        ..self.scenes[s].clone()
                    });
                }
                out.scenes_of_object.push(kept_scenes);
                kept_objects.push(object);
            }
            out.objects_of_category.push(kept_objects);
        }
        out
    }

    /// Category of every picture of the full set (`None` outside this catalog).
    pub fn category_of_pictures(&self) -> Vec<Option<usize>> {
        let mut out = vec![None; self.n_pictures];
        for s in &self.scenes {
            for &p in &s.pictures {
                out[p] = Some(s.category);
            }
        }
        out
    }

    /// The scenes a view scorer learns from: every scene with a reference view as it is
    /// and, for objects whose pictures all carry their azimuth in the object's frame, one
    /// *turned* scene per other picture at the reference elevation: the object as if turned
    /// so that this picture were taken from the reference pose, its views the object's
    /// pictures at the same poses relative to it as the scene's own views (those that
    /// exist). COIL-100's turntable gives 72 scenes per object instead of 3; a scorer that
    /// transfers "which rotation was good for an object that looked like this" then has
    /// every starting angle of the training objects to match a new reference view against.
    pub fn training_layouts(&self) -> Vec<SceneLayout> {
        let mut out = Vec::new();
        for (si, s) in self.scenes.iter().enumerate() {
            let Some(r) = s.reference else { continue };
            let own: Vec<ViewOf> = s
                .pictures
                .iter()
                .map(|&p| ViewOf {
                    pose: self.angles[p],
                    picture: p,
                })
                .collect();
            out.push(SceneLayout {
                scene: si,
                reference: r,
                views: own,
                turned: false,
            });
        }
        let originals = out.len();
        for i in 0..originals {
            let (si, r) = (out[i].scene, out[i].reference);
            out.extend(self.turned_layouts(si, r));
        }
        out
    }

    /// The turned scenes of scene `si` (reference picture `r`), see [`Self::training_layouts`].
    fn turned_layouts(&self, si: usize, r: usize) -> Vec<SceneLayout> {
        let s = &self.scenes[si];
        let object_pictures: Vec<usize> = self.scenes_of_object[s.object]
            .iter()
            .flat_map(|&o| self.scenes[o].pictures.iter().copied())
            .collect();
        let Some(azimuths) = object_pictures
            .iter()
            .map(|&p| self.object_azimuths[p])
            .collect::<Option<Vec<f64>>>()
        else {
            return Vec::new();
        };
        let key = |azimuth: f64, phi: f64| {
            let a = (azimuth.rem_euclid(360.0) * 1e3).round() as i64 % 360_000;
            (a, (phi * 1e3).round() as i64)
        };
        let by_pose: HashMap<(i64, i64), usize> = object_pictures
            .iter()
            .zip(&azimuths)
            .map(|(&p, &a)| (key(a, self.angles[p].1), p))
            .collect();
        let (ref_theta, ref_phi) = self.angles[r];
        let mut out = Vec::new();
        // Only this scene's pictures become references of its turned copies, so that each
        // picture of the object is a reference once.
        for &p in &s.pictures {
            if p == r || (self.angles[p].1 - ref_phi).abs() > SAME_ANGLE_DEG {
                continue;
            }
            let base = self.object_azimuths[p].unwrap_or(0.0);
            let views: Vec<ViewOf> = s
                .pictures
                .iter()
                .filter_map(|&v| {
                    let (theta, phi) = self.angles[v];
                    let turned = base + (theta - ref_theta);
                    by_pose.get(&key(turned, phi)).map(|&picture| ViewOf {
                        pose: (theta, phi),
                        picture,
                    })
                })
                .collect();
            if views.len() > 1 {
                out.push(SceneLayout {
                    scene: si,
                    reference: p,
                    views,
                    turned: true,
                });
            }
        }
        out
    }
}

/// A scene as a scorer sees it: the reference picture and which picture shows each pose.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneLayout {
    /// The scene it comes from (category and object).
    pub scene: usize,
    pub reference: usize,
    pub views: Vec<ViewOf>,
    /// Made from another picture of the object ([`ViewCatalog::training_layouts`]).
    pub turned: bool,
}

/// The picture of a layout seen from `pose` (the scene's own angles).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ViewOf {
    pub pose: (f64, f64),
    pub picture: usize,
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// `categories` x `objects` x `scenes` x `views` pictures, views at theta 0, 5, 10, ...
    pub(crate) fn grid(
        categories: usize,
        objects: usize,
        scenes: usize,
        views: usize,
    ) -> Vec<PictureInfo> {
        let mut out = Vec::new();
        for c in 0..categories {
            for o in 0..objects {
                for s in 0..scenes {
                    for v in 0..views {
                        out.push(PictureInfo {
                            category: format!("c{c}"),
                            object: format!("c{c}-o{o}"),
                            scene: format!("c{c}-o{o}-s{s}"),
                            theta_deg: 5.0 * v as f64,
                            phi_deg: 0.0,
                            object_azimuth_deg: None,
                        });
                    }
                }
            }
        }
        out
    }

    #[test]
    fn groups_pictures_and_finds_references() {
        let c = ViewCatalog::new(&grid(3, 2, 3, 4), (0.0, 0.0)).unwrap();
        assert_eq!(c.n_categories(), 3);
        assert_eq!(c.scenes.len(), 18);
        assert_eq!(c.scenes_of_object.len(), 6);
        assert!(c.scenes.iter().all(|s| s.pictures.len() == 4));
        assert_eq!(c.scenes[1].reference, Some(4));
        let r = c.restricted(|k| k != 1);
        assert_eq!(r.n_categories(), 2);
        assert_eq!(r.scenes.len(), 12);
        assert_eq!(
            r.scenes[6].pictures[0], 48,
            "indices of the full set are kept"
        );
        assert_eq!(r.category_of_pictures().iter().flatten().count(), 48);
    }

    #[test]
    fn rejects_inconsistent_metadata() {
        let mut p = grid(2, 1, 1, 2);
        p[3].category = "c0".into();
        assert!(ViewCatalog::new(&p, (0.0, 0.0)).is_err());
        let mut p = grid(2, 1, 1, 2);
        p[0].theta_deg = f64::NAN;
        assert!(ViewCatalog::new(&p, (0.0, 0.0)).is_err());
        assert!(ViewCatalog::new(&grid(1, 2, 2, 2), (0.0, 0.0)).is_err());
        let mut p = grid(2, 1, 1, 2);
        p[1].object_azimuth_deg = Some(f64::INFINITY);
        assert!(ViewCatalog::new(&p, (0.0, 0.0)).is_err());
    }

    /// Objects on a turntable: 3 scenes of 4 views 30 degrees apart cover the circle.
    fn turntable(categories: usize, with_azimuths: bool) -> Vec<PictureInfo> {
        let mut p = grid(categories, 1, 3, 4);
        for (i, pic) in p.iter_mut().enumerate() {
            pic.theta_deg = 30.0 * (i % 4) as f64;
            let scene = (i / 4) % 3;
            pic.object_azimuth_deg =
                with_azimuths.then_some(120.0 * scene as f64 + pic.theta_deg + 360.0);
        }
        p
    }

    #[test]
    fn training_layouts_turn_objects_with_known_azimuths() {
        let plain = ViewCatalog::new(&turntable(2, false), (0.0, 0.0)).unwrap();
        let layouts = plain.training_layouts();
        assert_eq!(layouts.len(), 6, "without azimuths, the scenes as they are");
        assert!(layouts.iter().all(|l| !l.turned && l.views.len() == 4));

        let c = ViewCatalog::new(&turntable(2, true), (0.0, 0.0)).unwrap();
        let layouts = c.training_layouts();
        assert_eq!(layouts.len(), 24, "every picture is a reference once");
        assert_eq!(layouts.iter().filter(|l| l.turned).count(), 18);
        let mut references: Vec<usize> = layouts.iter().map(|l| l.reference).collect();
        references.sort();
        assert_eq!(references, (0..24).collect::<Vec<_>>());
        let azimuth = |p: usize| c.object_azimuths[p].unwrap().rem_euclid(360.0);
        for l in &layouts {
            assert_eq!(l.views.len(), 4, "the circle is covered");
            let object = c.scenes[l.scene].object;
            for v in &l.views {
                let p = v.picture;
                let scene = c.scenes.iter().find(|s| s.pictures.contains(&p)).unwrap();
                assert_eq!(scene.object, object);
                let expected = (azimuth(l.reference) + v.pose.0).rem_euclid(360.0);
                assert!((azimuth(p) - expected).abs() < 1e-9, "{l:?}");
                assert_eq!(c.angles[p].1, v.pose.1);
            }
        }
    }
}
