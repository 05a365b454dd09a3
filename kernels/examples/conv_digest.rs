//! Prints a digest of the f32 convolution outputs (all three directions) over the keypoint
//! net's layers at two sizes, for comparing two builds bit for bit (`FURROW_TUNE=0` for the
//! built-in plans; `cargo run --release -p furrow-kernels --example conv_digest`).
use furrow_kernels::conv::{
    conv2d_backward_input, conv2d_backward_weight, conv2d_forward, Conv2dGeom,
};

fn sq(n: usize, c_in: usize, h: usize, w: usize, c_out: usize, k: usize, s: usize) -> Conv2dGeom {
    Conv2dGeom {
        n,
        c_in,
        h,
        w,
        c_out,
        kh: k,
        kw: k,
        stride: s,
        pad: k / 2,
    }
}
fn net(n: usize, h: usize, w: usize, c: usize) -> Vec<Conv2dGeom> {
    let mut v = vec![sq(n, 3, h, w, c, 7, 2), sq(n, c, h / 4, w / 4, c, 3, 1)];
    for (cin, cout, d) in [(c, 2 * c, 4), (2 * c, 4 * c, 8), (4 * c, 8 * c, 16)] {
        let (hi, wi) = (h / d, w / d);
        v.push(sq(n, cin, hi, wi, cout, 3, 2));
        v.push(sq(n, cout, hi / 2, wi / 2, cout, 3, 1));
        v.push(sq(n, cin, hi, wi, cout, 1, 2));
    }
    for (cup, d, cskip, cout) in [
        (8 * c, 32, 4 * c, 4 * c),
        (4 * c, 16, 2 * c, 2 * c),
        (2 * c, 8, c, c),
    ] {
        let (hi, wi) = (2 * (h / d), 2 * (w / d));
        v.push(sq(n, cup + cskip, hi, wi, cout, 3, 1));
        v.push(sq(n, cout, hi, wi, cout, 3, 1));
    }
    v.push(Conv2dGeom {
        pad: 0,
        ..sq(n, c, h / 4, w / 4, 3, 1, 1)
    });
    v
}
fn fill(len: usize, mut s: u64) -> Vec<f32> {
    (0..len)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32) / (1u64 << 23) as f32 - 1.0
        })
        .collect()
}
fn h(v: &[f32], acc: &mut u64) {
    for x in v {
        *acc = (*acc ^ x.to_bits() as u64).wrapping_mul(0x100000001b3);
    }
}
fn main() {
    let mut geoms = net(5, 128, 160, 64);
    geoms.extend(net(2, 224, 320, 32));
    let mut total = 0xcbf29ce484222325u64;
    for g in geoms {
        let (x, w, gy) = (fill(g.x_len(), 1), fill(g.w_len(), 2), fill(g.y_len(), 3));
        let mut acc = 0xcbf29ce484222325u64;
        let mut y = vec![0.0f32; g.y_len()];
        conv2d_forward(&x, &w, None, &g, &mut y);
        h(&y, &mut acc);
        let mut gx = vec![0.0f32; g.x_len()];
        conv2d_backward_input(&gy, &w, &g, &mut gx);
        h(&gx, &mut acc);
        let mut gw = vec![0.0f32; g.w_len()];
        conv2d_backward_weight(&x, &gy, &g, &mut gw);
        h(&gw, &mut acc);
        println!(
            "{:?} {:016x}",
            (g.n, g.c_in, g.h, g.w, g.c_out, g.kh, g.stride),
            acc
        );
        total ^= acc;
    }
    println!("total {total:016x}");
}
