//! Random clustering problems (thesis section 6.4.2): a number of categories, the
//! categories, a number of objects of each, the objects, a number of scenes of each object,
//! the scenes; the views (one per scene) are chosen afterwards by whoever uses the problem
//! (uniformly at random for the scores, by a view selector for an evaluation).
//!
//! The thesis takes one scene per object; COIL-100 has one object per category, so a problem
//! there needs several scenes of an object to have anything to cluster. Both are the same
//! sampler with different limits.

use rand::Rng;
use rand::seq::index::sample as sample_indices;

use super::ViewCatalog;

/// Limits of the random draws; every count is uniform between 1 (2 for categories) and its
/// limit, clipped to what the catalog has.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ProblemShape {
    pub min_categories: usize,
    pub max_categories: usize,
    pub max_objects_per_category: usize,
    pub max_scenes_per_object: usize,
}

impl Default for ProblemShape {
    fn default() -> Self {
        ProblemShape {
            min_categories: 2,
            max_categories: 15,
            max_objects_per_category: 3,
            max_scenes_per_object: 3,
        }
    }
}

impl ProblemShape {
    /// The first limit that cannot work, as `(field, why)`.
    pub fn check(&self) -> Result<(), (&'static str, String)> {
        if self.min_categories < 2 {
            return Err(("min_categories", "must be >= 2".into()));
        }
        if self.max_categories < self.min_categories || self.max_categories > 1000 {
            return Err((
                "max_categories",
                "must be between min_categories and 1000".into(),
            ));
        }
        if !(1..=1000).contains(&self.max_objects_per_category) {
            return Err(("max_objects_per_category", "must be in 1..=1000".into()));
        }
        if !(1..=1000).contains(&self.max_scenes_per_object) {
            return Err(("max_scenes_per_object", "must be in 1..=1000".into()));
        }
        Ok(())
    }
}

/// One problem: the scenes to sort and their true categories (codes `0..k`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Problem {
    pub scenes: Vec<usize>,
    pub truth: Vec<usize>,
    pub k: usize,
}

/// Draws `out` (reused between problems: no allocation once warm).
pub fn sample_problem<R: Rng>(
    catalog: &ViewCatalog,
    shape: &ProblemShape,
    rng: &mut R,
    out: &mut Problem,
) {
    out.scenes.clear();
    out.truth.clear();
    let n_categories = catalog.n_categories();
    let lo = shape.min_categories.min(n_categories);
    let hi = shape.max_categories.min(n_categories);
    out.k = rng.random_range(lo..=hi);
    for (code, c) in sample_indices(rng, n_categories, out.k)
        .into_iter()
        .enumerate()
    {
        let objects = &catalog.objects_of_category[c];
        let n_objects = rng.random_range(1..=shape.max_objects_per_category.min(objects.len()));
        for o in sample_indices(rng, objects.len(), n_objects) {
            let scenes = &catalog.scenes_of_object[objects[o]];
            let n_scenes = rng.random_range(1..=shape.max_scenes_per_object.min(scenes.len()));
            for s in sample_indices(rng, scenes.len(), n_scenes) {
                out.scenes.push(scenes[s]);
                out.truth.push(code);
            }
        }
    }
}

/// One uniformly random view of each scene of `problem`, into `pictures`.
pub fn random_views<R: Rng>(
    catalog: &ViewCatalog,
    problem: &Problem,
    rng: &mut R,
    pictures: &mut Vec<usize>,
) {
    pictures.clear();
    pictures.extend(problem.scenes.iter().map(|&s| {
        let p = &catalog.scenes[s].pictures;
        p[rng.random_range(0..p.len())]
    }));
}

#[cfg(test)]
mod tests {
    use super::super::tests::grid;
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn problems_respect_the_limits_and_the_hierarchy() {
        let c = ViewCatalog::new(&grid(6, 2, 3, 4), (0.0, 0.0)).unwrap();
        let shape = ProblemShape {
            max_categories: 4,
            ..Default::default()
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut p = Problem::default();
        let mut sizes = std::collections::BTreeSet::new();
        for _ in 0..500 {
            sample_problem(&c, &shape, &mut rng, &mut p);
            assert!((2..=4).contains(&p.k));
            assert_eq!(p.truth.iter().max().unwrap() + 1, p.k);
            let mut seen = p.scenes.clone();
            seen.sort();
            seen.dedup();
            assert_eq!(seen.len(), p.scenes.len(), "no scene twice");
            for (&s, &t) in p.scenes.iter().zip(&p.truth) {
                let first = p.truth.iter().position(|&u| u == t).unwrap();
                assert_eq!(c.scenes[s].category, c.scenes[p.scenes[first]].category);
            }
            sizes.insert(p.scenes.len());
        }
        assert_eq!(*sizes.first().unwrap(), 2);
        assert!(
            *sizes.last().unwrap() > 12,
            "up to 4 x 2 x 3 scenes: {sizes:?}"
        );
        let mut views = Vec::new();
        random_views(&c, &p, &mut rng, &mut views);
        for (&v, &s) in views.iter().zip(&p.scenes) {
            assert!(c.scenes[s].pictures.contains(&v));
        }
    }
}
