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
            catalog.angles.push((p.theta_deg, p.phi_deg));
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
    }
}
