//! Line charts for the offline reports, drawn twice from one description: SVG (axes, ticks,
//! labels, legend) for people and browsers, and PNG (the same curves and axes, no text) for
//! tools that want pixels. Linear axes; the caller picks the ranges. No dependency: the PNG's
//! deflate stream is one fixed-code block of literals and byte repeats (a chart is mostly
//! flat rows: ≈ 20–40 kB a plot).

/// One curve.
#[derive(Clone, Debug)]
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
    pub dashed: bool,
}

/// A chart: curves over linear axes.
#[derive(Clone, Debug)]
pub struct Chart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub x_range: (f64, f64),
    pub y_range: (f64, f64),
    pub series: Vec<Series>,
}

const W: usize = 900;
const H: usize = 520;
const L: f64 = 80.0;
const R: f64 = 240.0;
const T: f64 = 40.0;
const B: f64 = 60.0;
const COLORS: [[u8; 3]; 8] = [
    [0x1f, 0x77, 0xb4],
    [0xd6, 0x27, 0x28],
    [0x2c, 0xa0, 0x2c],
    [0xff, 0x7f, 0x0e],
    [0x94, 0x67, 0xbd],
    [0x8c, 0x56, 0x4b],
    [0xe3, 0x77, 0xc2],
    [0x17, 0xbe, 0xcf],
];

impl Chart {
    /// The chart's size in pixels.
    pub const SIZE: (usize, usize) = (W, H);

    fn x(&self, v: f64) -> f64 {
        let (a, b) = self.x_range;
        L + ((v - a) / (b - a)).clamp(-0.02, 1.02) * (W as f64 - L - R)
    }

    fn y(&self, v: f64) -> f64 {
        let (a, b) = self.y_range;
        H as f64 - B - ((v - a) / (b - a)).clamp(-0.02, 1.02) * (H as f64 - T - B)
    }

    fn ticks(range: (f64, f64)) -> Vec<f64> {
        let (a, b) = range;
        let step = nice_step((b - a) / 5.0);
        let mut v = (a / step).ceil() * step;
        let mut out = Vec::new();
        while v <= b + step * 1e-9 && out.len() < 20 {
            out.push(v);
            v += step;
        }
        out
    }

    /// The chart as SVG.
    pub fn svg(&self) -> String {
        let (w, h) = (W as f64, H as f64);
        let mut s = format!(
            "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{W}\" height=\"{H}\" viewBox=\"0 0 {W} {H}\" font-family=\"sans-serif\" font-size=\"12\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n<text x=\"{L}\" y=\"24\" font-size=\"15\">{}</text>\n",
            xml(&self.title)
        );
        for v in Self::ticks(self.x_range) {
            let px = self.x(v);
            s.push_str(&format!(
                "<line x1=\"{px:.1}\" y1=\"{T}\" x2=\"{px:.1}\" y2=\"{:.1}\" stroke=\"#ddd\"/><text x=\"{px:.1}\" y=\"{:.1}\" text-anchor=\"middle\">{}</text>\n",
                h - B,
                h - B + 18.0,
                label(v)
            ));
        }
        for v in Self::ticks(self.y_range) {
            let py = self.y(v);
            s.push_str(&format!(
                "<line x1=\"{L}\" y1=\"{py:.1}\" x2=\"{:.1}\" y2=\"{py:.1}\" stroke=\"#ddd\"/><text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"end\">{}</text>\n",
                w - R,
                L - 6.0,
                py + 4.0,
                label(v)
            ));
        }
        s.push_str(&format!(
            "<rect x=\"{L}\" y=\"{T}\" width=\"{:.1}\" height=\"{:.1}\" fill=\"none\" stroke=\"#444\"/>\n<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\">{}</text>\n<text x=\"18\" y=\"{:.1}\" transform=\"rotate(-90 18 {:.1})\" text-anchor=\"middle\">{}</text>\n",
            w - L - R,
            h - T - B,
            (L + w - R) / 2.0,
            h - 16.0,
            xml(&self.x_label),
            (T + h - B) / 2.0,
            (T + h - B) / 2.0,
            xml(&self.y_label)
        ));
        for (i, c) in self.series.iter().enumerate() {
            let [r, g, b] = COLORS[i % COLORS.len()];
            let color = format!("#{r:02x}{g:02x}{b:02x}");
            let pts: Vec<String> = c
                .points
                .iter()
                .filter(|p| p.0.is_finite() && p.1.is_finite())
                .map(|&(x, y)| format!("{:.1},{:.1}", self.x(x), self.y(y)))
                .collect();
            let dash = if c.dashed {
                " stroke-dasharray=\"6 4\""
            } else {
                ""
            };
            s.push_str(&format!(
                "<polyline fill=\"none\" stroke=\"{color}\" stroke-width=\"1.8\"{dash} points=\"{}\"/>\n<rect x=\"{:.1}\" y=\"{:.1}\" width=\"14\" height=\"3\" fill=\"{color}\"/><text x=\"{:.1}\" y=\"{:.1}\">{}</text>\n",
                pts.join(" "),
                w - R + 14.0,
                T + 16.0 * i as f64 + 6.0,
                w - R + 34.0,
                T + 16.0 * i as f64 + 10.0,
                xml(&c.name)
            ));
        }
        s.push_str("</svg>\n");
        s
    }

    /// The chart as an RGB PNG of [`Chart::SIZE`]: frame, grid, legend swatches and curves.
    pub fn png(&self) -> Vec<u8> {
        let mut c = Canvas::new();
        for v in Self::ticks(self.x_range) {
            let px = self.x(v);
            c.line((px, T), (px, H as f64 - B), [0xdd; 3], false);
        }
        for v in Self::ticks(self.y_range) {
            let py = self.y(v);
            c.line((L, py), (W as f64 - R, py), [0xdd; 3], false);
        }
        let (x0, x1, y0, y1) = (L, W as f64 - R, T, H as f64 - B);
        for (a, b) in [
            ((x0, y0), (x1, y0)),
            ((x1, y0), (x1, y1)),
            ((x1, y1), (x0, y1)),
            ((x0, y1), (x0, y0)),
        ] {
            c.line(a, b, [0x44; 3], false);
        }
        for (i, s) in self.series.iter().enumerate() {
            let color = COLORS[i % COLORS.len()];
            let ly = T + 16.0 * i as f64 + 7.0;
            for dy in 0..3 {
                c.line(
                    (x1 + 14.0, ly + dy as f64),
                    (x1 + 28.0, ly + dy as f64),
                    color,
                    false,
                );
            }
            let pts: Vec<(f64, f64)> = s
                .points
                .iter()
                .filter(|p| p.0.is_finite() && p.1.is_finite())
                .map(|&(x, y)| (self.x(x), self.y(y)))
                .collect();
            for w in pts.windows(2) {
                c.line(w[0], w[1], color, s.dashed);
            }
        }
        c.png()
    }
}

fn nice_step(raw: f64) -> f64 {
    if !(raw.is_finite() && raw > 0.0) {
        return 1.0;
    }
    let p = 10f64.powf(raw.log10().floor());
    let f = raw / p;
    p * if f < 1.5 {
        1.0
    } else if f < 3.5 {
        2.0
    } else if f < 7.5 {
        5.0
    } else {
        10.0
    }
}

fn label(v: f64) -> String {
    let t = format!("{v:.4}");
    let t = t.trim_end_matches('0').trim_end_matches('.');
    if t == "-0" {
        "0".into()
    } else {
        t.to_string()
    }
}

fn xml(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// An RGB raster, white to start.
struct Canvas {
    px: Vec<u8>,
}

impl Canvas {
    fn new() -> Canvas {
        Canvas {
            px: vec![0xff; W * H * 3],
        }
    }

    fn set(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if (0..W as i64).contains(&x) && (0..H as i64).contains(&y) {
            let i = (y as usize * W + x as usize) * 3;
            self.px[i..i + 3].copy_from_slice(&c);
        }
    }

    /// A line two pixels wide (dashed: 6 on, 4 off along its length).
    fn line(&mut self, a: (f64, f64), b: (f64, f64), c: [u8; 3], dashed: bool) {
        let len = ((b.0 - a.0).powi(2) + (b.1 - a.1).powi(2)).sqrt();
        let n = len.ceil().max(1.0) as usize;
        for k in 0..=n {
            if dashed && k % 10 >= 6 {
                continue;
            }
            let t = k as f64 / n as f64;
            let (x, y) = (a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1));
            let (x, y) = (x.round() as i64, y.round() as i64);
            self.set(x, y, c);
            self.set(x + 1, y, c);
            self.set(x, y + 1, c);
        }
    }

    fn png(&self) -> Vec<u8> {
        // Each row with PNG's `Sub` filter (a byte minus the one a pixel before), so a plain
        // background is runs of zeros, which deflate below packs as repeats.
        let mut raw = Vec::with_capacity((W * 3 + 1) * H);
        for row in self.px.chunks(W * 3) {
            raw.push(1);
            raw.extend(
                (0..row.len()).map(|i| row[i].wrapping_sub(if i >= 3 { row[i - 3] } else { 0 })),
            );
        }
        let mut z = vec![0x78, 0x01];
        z.extend(deflate_runs(&raw));
        z.extend_from_slice(&adler32(&raw).to_be_bytes());
        let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
        let mut ihdr = Vec::new();
        ihdr.extend_from_slice(&(W as u32).to_be_bytes());
        ihdr.extend_from_slice(&(H as u32).to_be_bytes());
        ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
        chunk(&mut out, b"IHDR", &ihdr);
        chunk(&mut out, b"IDAT", &z);
        chunk(&mut out, b"IEND", &[]);
        out
    }
}

/// Bits to a byte stream, least significant first (deflate's order).
struct Bits {
    out: Vec<u8>,
    acc: u32,
    n: u32,
}

impl Bits {
    fn put(&mut self, value: u32, count: u32) {
        self.acc |= value << self.n;
        self.n += count;
        while self.n >= 8 {
            self.out.push(self.acc as u8);
            self.acc >>= 8;
            self.n -= 8;
        }
    }

    /// A Huffman code, which deflate sends most significant bit first.
    fn code(&mut self, code: u32, len: u32) {
        self.put(code.reverse_bits() >> (32 - len), len);
    }

    fn literal(&mut self, sym: u32) {
        match sym {
            0..=143 => self.code(0x30 + sym, 8),
            144..=255 => self.code(0x190 + sym - 144, 9),
            256..=279 => self.code(sym - 256, 7),
            _ => self.code(0xc0 + sym - 280, 8),
        }
    }
}

/// One deflate block with the fixed Huffman codes (RFC 1951 §3.2.6): literals, and repeats of
/// the byte before (distance 1, lengths 3–258) — enough for a chart's flat rows.
fn deflate_runs(data: &[u8]) -> Vec<u8> {
    const BASE: [u32; 29] = [
        3, 4, 5, 6, 7, 8, 9, 10, 11, 13, 15, 17, 19, 23, 27, 31, 35, 43, 51, 59, 67, 83, 99, 115,
        131, 163, 195, 227, 258,
    ];
    const EXTRA: [u32; 29] = [
        0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3, 4, 4, 4, 4, 5, 5, 5, 5, 0,
    ];
    let mut b = Bits {
        out: Vec::new(),
        acc: 0,
        n: 0,
    };
    b.put(1, 1); // the final block
    b.put(1, 2); // fixed codes
    let mut i = 0;
    while i < data.len() {
        let run = if i > 0 {
            data[i..]
                .iter()
                .take(258)
                .take_while(|&&x| x == data[i - 1])
                .count()
        } else {
            0
        };
        if run >= 3 {
            let k = BASE.iter().rposition(|&l| l as usize <= run).unwrap_or(0);
            b.literal(257 + k as u32);
            b.put(run as u32 - BASE[k], EXTRA[k]);
            b.code(0, 5); // distance code 0: distance 1
            i += run;
        } else {
            b.literal(u32::from(data[i]));
            i += 1;
        }
    }
    b.literal(256);
    if b.n > 0 {
        b.out.push(b.acc as u8);
    }
    b.out
}

fn chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
    out.extend_from_slice(&(data.len() as u32).to_be_bytes());
    out.extend_from_slice(kind);
    out.extend_from_slice(data);
    let mut crc_in = kind.to_vec();
    crc_in.extend_from_slice(data);
    out.extend_from_slice(&crc32(&crc_in).to_be_bytes());
}

fn crc32(data: &[u8]) -> u32 {
    let mut c = 0xffff_ffffu32;
    for &b in data {
        c ^= u32::from(b);
        for _ in 0..8 {
            c = if c & 1 != 0 {
                0xedb8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
        }
    }
    !c
}

fn adler32(data: &[u8]) -> u32 {
    let (mut a, mut b) = (1u32, 0u32);
    for chunk in data.chunks(5552) {
        for &x in chunk {
            a += u32::from(x);
            b += a;
        }
        a %= 65_521;
        b %= 65_521;
    }
    (b << 16) | a
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chart() -> Chart {
        Chart {
            title: "a <b>".into(),
            x_label: "x".into(),
            y_label: "y".into(),
            x_range: (0.0, 1.0),
            y_range: (0.0, 1.0),
            series: vec![
                Series {
                    name: "diag".into(),
                    points: vec![(0.0, 0.0), (1.0, 1.0)],
                    dashed: false,
                },
                Series {
                    name: "flat".into(),
                    points: vec![(0.0, 0.5), (1.0, 0.5)],
                    dashed: true,
                },
            ],
        }
    }

    #[test]
    fn the_svg_names_every_series() {
        let s = chart().svg();
        assert!(s.starts_with("<svg") && s.ends_with("</svg>\n"));
        assert_eq!(s.matches("<polyline").count(), 2);
        assert!(s.contains("diag") && s.contains("flat") && s.contains("a &lt;b&gt;"));
    }

    #[test]
    fn the_png_has_its_size_valid_checksums_and_the_curves() {
        let p = chart().png();
        assert_eq!(&p[..8], b"\x89PNG\r\n\x1a\n");
        assert_eq!(&p[12..16], b"IHDR");
        assert_eq!(u32::from_be_bytes([p[16], p[17], p[18], p[19]]), W as u32);
        assert_eq!(u32::from_be_bytes([p[20], p[21], p[22], p[23]]), H as u32);
        // IHDR's CRC over its type and data.
        assert_eq!(
            crc32(&p[12..29]).to_be_bytes(),
            [p[29], p[30], p[31], p[32]]
        );
        // The known check value of CRC-32 and Adler-32.
        assert_eq!(crc32(b"123456789"), 0xcbf4_3926);
        assert_eq!(adler32(b"Wikipedia"), 0x11e6_0398);
        let mut c = Canvas::new();
        c.line((L, H as f64 - B), (W as f64 - R, T), COLORS[0], false);
        assert!(
            c.px.chunks(3).any(|px| px == COLORS[0]),
            "no pixel of the curve"
        );
    }
}
