//! Property test: every tensor a client can send, over shapes (negative, zero, huge, overflowing
//! products), dtypes (valid and not) and data lengths, is either decoded into exactly its shape's
//! values or refused with INVALID_ARGUMENT naming the field; none panics.

use std::panic::{AssertUnwindSafe, catch_unwind};
use tissuescan_proto::convert::{action, actions, floats};
use tissuescan_proto::v1 as pb;
use tonic::{Code, Status};

/// Dimension values a hostile client might pick: ordinary ones and the edges of i64.
const DIMS: [i64; 12] = [0, 1, 2, 3, 7, -1, -3, 1 << 31, 1 << 62, i64::MAX, i64::MIN, 4_611_686_018_427_387_904 / 3];

/// A small deterministic generator (SplitMix64), so a failure names a reproducible case.
struct Cases(u64);

impl Cases {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }

    fn tensor(&mut self) -> pb::Tensor {
        let rank = self.below(5);
        let shape: Vec<i64> = (0..rank).map(|_| DIMS[self.below(DIMS.len())]).collect();
        let dtype = self.below(8) as i32 - 1;
        // Lengths near what the shape would need (when it is small) and arbitrary ones.
        let len = match self.below(3) {
            0 => self.below(64),
            1 => {
                let need = shape.iter().try_fold(4usize, |n, &d| n.checked_mul(usize::try_from(d).ok()?));
                need.filter(|&n| n <= 4096).unwrap_or(12)
            }
            _ => 8 * shape.iter().map(|&d| d.clamp(0, 8) as usize).product::<usize>(),
        };
        pb::Tensor { dtype, shape, data: vec![0; len] }
    }
}

/// What a decode of `field` must give: exactly the shape's values, or INVALID_ARGUMENT naming it.
fn check(field: &str, t: &pb::Tensor, result: Result<Vec<f32>, Status>) {
    match result {
        Ok(values) => {
            let count: i128 = t.shape.iter().map(|&d| i128::from(d)).product();
            assert_eq!(values.len() as i128, count, "{field}: {} values for shape {:?}", values.len(), t.shape);
        }
        Err(e) => {
            assert_eq!(e.code(), Code::InvalidArgument, "{field} {t:?}: {e:?}");
            assert!(e.message().contains(&format!("`{field}`")), "{field} {t:?}: {} does not name it", e.message());
        }
    }
}

#[test]
fn no_tensor_panics_and_every_refusal_names_its_field() {
    let mut cases = Cases(44);
    let mut accepted = 0;
    for _ in 0..20_000 {
        let t = cases.tensor();
        let outcome = catch_unwind(AssertUnwindSafe(|| {
            let values = floats(&t, "position");
            accepted += usize::from(values.is_ok());
            check("position", &t, values);
            check("action", &t, action(Some(&t)));
            check("actions", &t, actions(Some(&t), 2).map(|a| a.concat()));
        }));
        assert!(outcome.is_ok(), "decoding {t:?} panicked");
    }
    // The generator reaches both outcomes, so the test can fail either way.
    assert!(accepted > 100, "only {accepted} tensors decoded");
}

#[test]
fn an_overflowing_shape_is_invalid_argument() {
    let t = pb::Tensor { dtype: pb::Dtype::Float32 as i32, shape: vec![3, 1 << 62], data: vec![0; 12] };
    let e = action(Some(&t)).unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("`action`"), "{}", e.message());
}
