//! `conv_fwd_f32_into` (the runner's entry: padded slabs for stride 1, a fused leaky ReLU)
//! against `conv_fwd` (the training path) on the same data: the same packed weights, taps and
//! kernel, so the sums agree exactly, at every pad, group and kernel size the core uses.

use cbem_conv::{conv_fwd, conv_fwd_f32_into, Geom, Rayon};

mod common;
use common::values;

fn geom(
    n: usize,
    (cin, cout, groups): (usize, usize, usize),
    i: [usize; 3],
    k: usize,
    p: usize,
) -> Geom {
    let o = i.map(|v| v + 2 * p - k + 1);
    Geom {
        n,
        cin,
        cout,
        groups,
        i,
        o,
        k: [k; 3],
        s: [1; 3],
        p: [p; 3],
    }
}

#[test]
fn slabs_and_the_fused_activation_match_the_training_forward() {
    let cases = [
        geom(1, (17, 8, 1), [8, 40, 70], 3, 1),
        geom(2, (5, 7, 1), [3, 9, 11], 3, 1),
        geom(1, (8, 6, 2), [4, 33, 20], 3, 1),
        geom(1, (4, 3, 1), [5, 6, 7], 3, 0),
        geom(1, (6, 4, 1), [4, 700, 9], 3, 1),
    ];
    for (ci, g) in cases.iter().enumerate() {
        let x = values(g.n * g.cin * g.isz(), 1 + ci as u32);
        let w = values(g.cout * g.cin_g() * g.kvol(), 100 + ci as u32);
        let b = values(g.cout, 200 + ci as u32);
        let want = conv_fwd(g, &x, &w, Some(&b));
        let mut got = vec![f32::NAN; want.len()];
        conv_fwd_f32_into(g, &x, &w, Some(&b), &mut got, &Rayon, None);
        assert_eq!(got, want, "case {ci}: {g:?}");
        let leaky: Vec<f32> = want
            .iter()
            .map(|&v| if v < 0.0 { 0.1 * v } else { v })
            .collect();
        conv_fwd_f32_into(g, &x, &w, Some(&b), &mut got, &Rayon, Some(0.1));
        assert_eq!(got, leaky, "case {ci} with the activation");
        let nobias = conv_fwd(g, &x, &w, None);
        conv_fwd_f32_into(g, &x, &w, None, &mut got, &Rayon, None);
        assert_eq!(got, nobias, "case {ci} without a bias");
    }
}
