//! Lineage: whether one version descends from the other (through `parents`), the generating
//! descriptor of each, and a structural diff of what they were built with.

use std::collections::{BTreeMap, BTreeSet, VecDeque};

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::error::{Error, Result};
use crate::format::VersionId;
use crate::load::Dataset;
use crate::store::Store;

/// Most manifests walked looking for an ancestor (a hostile chain of parents stops here).
const MAX_WALK: usize = 100_000;

/// How A and B are related through `parents`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Relation {
    /// One version.
    Same,
    /// B descends from A.
    AAncestorOfB,
    /// A descends from B.
    BAncestorOfA,
    /// Neither descends from the other (as far as the stores hold the parents).
    Unrelated,
}

/// A version's generating descriptor (the paper's Table 2 column).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct GeneratorSide {
    /// Descriptor name (e.g. `psift`, `Pore-HyNet-V1`).
    pub name: String,
    /// Architecture.
    pub architecture: String,
    /// The version the descriptor was trained on.
    pub trained_on: Option<String>,
}

/// One option whose value differs: `None` where a side does not have it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OptionChange {
    /// Dotted path, e.g. `provenance.anchor_threshold_px` or `provenance.builder.options.dog`.
    pub path: String,
    /// A's value.
    pub a: Option<Value>,
    /// B's value.
    pub b: Option<Value>,
}

/// Lineage of the pair.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Lineage {
    /// How they are related.
    pub relation: Relation,
    /// The descendant's chain of version ids back to the ancestor (both ends included; empty
    /// when unrelated).
    pub path: Vec<String>,
    /// A's generating descriptor.
    pub generator_a: GeneratorSide,
    /// B's generating descriptor.
    pub generator_b: GeneratorSide,
    /// Everything of `provenance` (but the subject list, which the subjects section diffs) and
    /// `pair_source` that differs, leaf by leaf.
    pub options: Vec<OptionChange>,
}

pub(super) fn lineage(a: &Dataset, b: &Dataset) -> Result<Lineage> {
    let (ia, ib) = (a.id(), b.id());
    let (relation, path) = if ia == ib {
        (Relation::Same, vec![ia.to_hex()])
    } else if let Some(p) = path_to(&[b.store(), a.store()], ib, ia)? {
        (Relation::AAncestorOfB, p)
    } else if let Some(p) = path_to(&[a.store(), b.store()], ia, ib)? {
        (Relation::BAncestorOfA, p)
    } else {
        (Relation::Unrelated, Vec::new())
    };
    let generator = |ds: &Dataset| {
        let g = &ds.manifest().provenance.generator;
        GeneratorSide {
            name: g.name.clone(),
            architecture: g.architecture.clone(),
            trained_on: g.trained_on.map(|v| v.to_hex()),
        }
    };
    Ok(Lineage {
        relation,
        path,
        generator_a: generator(a),
        generator_b: generator(b),
        options: option_changes(&settings(a)?, &settings(b)?),
    })
}

/// The chain from `from` back to `to` through parents, breadth first (shortest), reading
/// manifests from the first store that has each.
fn path_to(stores: &[&Store], from: VersionId, to: VersionId) -> Result<Option<Vec<String>>> {
    let mut came_from: BTreeMap<VersionId, VersionId> = BTreeMap::new();
    let mut seen = BTreeSet::from([from]);
    let mut queue = VecDeque::from([from]);
    while let Some(id) = queue.pop_front() {
        if id == to {
            let mut chain = vec![to];
            while let Some(prev) = came_from.get(chain.last().unwrap_or(&to)) {
                chain.push(*prev);
            }
            chain.reverse();
            return Ok(Some(chain.iter().map(VersionId::to_hex).collect()));
        }
        if seen.len() > MAX_WALK {
            return Err(Error::LimitExceeded {
                what: format!("ancestors of {from} walked looking for {to}"),
                value: seen.len() as u64,
                limit: MAX_WALK as u64,
            });
        }
        let Some(manifest) = manifest_in(stores, &id)? else {
            continue;
        };
        for parent in manifest.parents {
            if seen.insert(parent) {
                came_from.insert(parent, id);
                queue.push_back(parent);
            }
        }
    }
    Ok(None)
}

fn manifest_in(stores: &[&Store], id: &VersionId) -> Result<Option<crate::format::Manifest>> {
    for store in stores {
        // An unreachable remote store is an error, never an absent parent.
        if store.has(id)? {
            return store.manifest(id).map(Some);
        }
    }
    Ok(None)
}

/// What a version was built with: its provenance without the subject list, and its pairs.
fn settings(ds: &Dataset) -> Result<Value> {
    let m = ds.manifest();
    let json = |what: &str, v: serde_json::Result<Value>| {
        v.map_err(|e| Error::input(format!("manifest {}", ds.id()), what, e.to_string()))
    };
    let mut provenance = json("provenance", serde_json::to_value(&m.provenance))?;
    if let Some(source) = provenance.get_mut("source").and_then(Value::as_object_mut) {
        source.remove("subjects");
    }
    let pairs = json("pair_source", serde_json::to_value(&m.pair_source))?;
    Ok(serde_json::json!({ "provenance": provenance, "pair_source": pairs }))
}

/// Leaf-by-leaf differences of two JSON values: objects recursively by key, anything else
/// (arrays included) compared whole.
pub(super) fn option_changes(a: &Value, b: &Value) -> Vec<OptionChange> {
    let mut out = Vec::new();
    walk("", Some(a), Some(b), &mut out);
    out
}

fn walk(path: &str, a: Option<&Value>, b: Option<&Value>, out: &mut Vec<OptionChange>) {
    match (a, b) {
        (Some(Value::Object(x)), Some(Value::Object(y))) => {
            let keys: BTreeSet<&String> = x.keys().chain(y.keys()).collect();
            for k in keys {
                let sub = if path.is_empty() {
                    k.clone()
                } else {
                    format!("{path}.{k}")
                };
                walk(&sub, x.get(k), y.get(k), out);
            }
        }
        (x, y) if x != y => out.push(OptionChange {
            path: path.to_string(),
            a: x.cloned(),
            b: y.cloned(),
        }),
        _ => {}
    }
}

#[cfg(test)]
mod tests {
    use super::option_changes;
    use serde_json::json;

    #[test]
    fn changes_are_leaves_by_path() {
        let a = json!({"p": {"t": 5.0, "o": {"k": 1, "gone": true}, "list": [1, 2]}});
        let b = json!({"p": {"t": 5.0, "o": {"k": 2, "new": "x"}, "list": [1, 3]}});
        let got: Vec<(String, String)> = option_changes(&a, &b)
            .into_iter()
            .map(|c| (c.path, format!("{:?} → {:?}", c.a, c.b)))
            .collect();
        let paths: Vec<&str> = got.iter().map(|(p, _)| p.as_str()).collect();
        assert_eq!(paths, ["p.list", "p.o.gone", "p.o.k", "p.o.new"]);
        assert!(option_changes(&a, &a).is_empty());
    }
}
