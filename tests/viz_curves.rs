//! `curves.png` (src/viz/curves.rs, written by `matr::train::write_curves`): synthetic logs drawn where the axes say they must be, and
//! logs without steps, without epoch lines or with garbage drawn without a panic.

use image::{Rgb, RgbImage};
use matr::train::write_curves;
use matr::viz::curves::{
    self, Rect, COARSE, HEIGHT, LOSS_PLOT, METRICS, METRIC_PLOT, TOTAL, WIDTH,
};
use std::collections::BTreeSet;

/// Three epochs of ten steps with constant losses, and epoch lines with PIR 25 %, RR 60 %, IR
/// null and FMR absent.
fn constant_log() -> String {
    let mut log = String::new();
    for epoch in 1..=3 {
        for _ in 0..10 {
            log.push_str(&format!(
                "{{\"kind\":\"step\",\"epoch\":{epoch},\"loss\":1.5,\"coarse\":0.5,\"fine\":0.9}}\n"
            ));
        }
        log.push_str(&format!(
            "{{\"kind\":\"epoch\",\"epoch\":{epoch},\"val_pir\":0.25,\"val_rr\":0.6,\"val_ir\":null}}\n"
        ));
    }
    log
}

/// (rows, columns) of the pixels of `colour` inside `r`.
fn pixels_of(img: &RgbImage, r: Rect, colour: Rgb<u8>) -> (BTreeSet<i32>, BTreeSet<i32>) {
    let (mut rows, mut cols) = (BTreeSet::new(), BTreeSet::new());
    for row in r.top..r.top + r.height {
        for col in r.left..r.left + r.width {
            if *img.get_pixel(col as u32, row as u32) == colour {
                rows.insert(row);
                cols.insert(col);
            }
        }
    }
    (rows, cols)
}

/// The row of value v on an axis from lo (bottom row) to hi (top row).
fn row_of(r: Rect, lo: f64, hi: f64, v: f64) -> i32 {
    r.top + ((hi - v) / (hi - lo) * (r.height - 1) as f64).round() as i32
}

#[test]
fn constant_curves_are_horizontal_lines_at_their_rows() {
    let img = curves::render(&constant_log(), None);
    assert_eq!(img.dimensions(), (WIDTH, HEIGHT));
    // Losses 0.5..1.5 at about five ticks: step 0.2, axis 0.4..1.6. The total is drawn with a
    // 3-pixel pen, so it covers its row and the rows either side, and nothing else.
    let r = row_of(LOSS_PLOT, 0.4, 1.6, 1.5);
    let (rows, cols) = pixels_of(&img, LOSS_PLOT, TOTAL);
    assert_eq!(rows, (r - 1..=r + 1).collect(), "total at row {r}");
    // From the first step (x = 0.1 of an epoch of 10) to the plot's right edge (x = 3).
    let first = LOSS_PLOT.left + (0.1 / 3.0 * (LOSS_PLOT.width - 1) as f64).round() as i32;
    assert_eq!(*cols.first().unwrap(), first - 1);
    assert_eq!(*cols.last().unwrap(), LOSS_PLOT.left + LOSS_PLOT.width - 1);
    let (rows, _) = pixels_of(&img, LOSS_PLOT, COARSE);
    let r = row_of(LOSS_PLOT, 0.4, 1.6, 0.5);
    assert_eq!(rows, (r - 1..=r + 1).collect(), "coarse at row {r}");

    // Metrics on 0..100 %: RR 60 % is a line with 7-pixel markers at epochs 1, 2 and 3.
    let (pir, ir, fmr, rr) = (METRICS[0].1, METRICS[1].1, METRICS[2].1, METRICS[3].1);
    let r = row_of(METRIC_PLOT, 0.0, 100.0, 60.0);
    let (rows, cols) = pixels_of(&img, METRIC_PLOT, rr);
    assert_eq!(rows, (r - 3..=r + 3).collect(), "rr at row {r}");
    let col_of =
        |x: f64| METRIC_PLOT.left + (x / 3.0 * (METRIC_PLOT.width - 1) as f64).round() as i32;
    assert_eq!(*cols.first().unwrap(), col_of(1.0) - 3);
    assert_eq!(
        *cols.last().unwrap(),
        METRIC_PLOT.left + METRIC_PLOT.width - 1
    );
    let r = row_of(METRIC_PLOT, 0.0, 100.0, 25.0);
    assert_eq!(
        pixels_of(&img, METRIC_PLOT, pir).0,
        (r - 3..=r + 3).collect()
    );
    // IR is null and FMR absent: not drawn.
    assert!(pixels_of(&img, METRIC_PLOT, ir).0.is_empty());
    assert!(pixels_of(&img, METRIC_PLOT, fmr).0.is_empty());
}

#[test]
fn logs_without_steps_or_epochs_draw_without_panicking() {
    for log in ["", "not json\n{}\n[1,2]\n{\"kind\":\"epoch\"}\n"] {
        let img = curves::render(log, None);
        assert_eq!(img.dimensions(), (WIDTH, HEIGHT));
        assert!(pixels_of(&img, LOSS_PLOT, TOTAL).0.is_empty());
    }
    // Steps of an unfinished first epoch, no epoch line: losses drawn, no metrics.
    let steps: String = (0..5)
        .map(|_| "{\"kind\":\"step\",\"epoch\":1,\"loss\":2,\"coarse\":1,\"fine\":1}\n")
        .collect();
    let img = curves::render(&steps, Some(10));
    assert!(!pixels_of(&img, LOSS_PLOT, TOTAL).0.is_empty());
    for (_, colour) in METRICS {
        assert!(pixels_of(&img, METRIC_PLOT, colour).0.is_empty());
    }
    // Half an epoch of 10: the curve ends at x = 0.5 of the one-epoch axis.
    let (_, cols) = pixels_of(&img, LOSS_PLOT, TOTAL);
    let half = LOSS_PLOT.left + (0.5 * (LOSS_PLOT.width - 1) as f64).round() as i32;
    assert_eq!(*cols.last().unwrap(), half + 1);
}

#[test]
fn write_leaves_only_the_png() {
    let dir = std::env::temp_dir().join(format!("matr-curves-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let log = dir.join("log.jsonl");
    std::fs::write(&log, constant_log()).unwrap();
    let out = dir.join("curves.png");
    write_curves(&log, &out, None).unwrap();
    let img = image::open(&out).unwrap().to_rgb8();
    assert!(img == curves::render(&constant_log(), None));
    let mut names: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    names.sort();
    assert_eq!(names, ["curves.png", "log.jsonl"]);
    let missing = write_curves(&dir.join("absent.jsonl"), &out, None).unwrap_err();
    assert!(missing.to_string().contains("absent.jsonl"), "{missing}");
    std::fs::remove_dir_all(&dir).unwrap();
}
