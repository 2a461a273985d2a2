fn load(p: &str) -> (ndarray::Array2<f64>, Vec<usize>) {
    let mut r = csv::Reader::from_path(p).unwrap();
    let mut rows = vec![]; let mut lab = vec![];
    for rec in r.records() { let rec = rec.unwrap(); let v: Vec<f64> = rec.iter().map(|x| x.parse().unwrap()).collect(); lab.push(v[v.len()-1] as usize); rows.push(v[..v.len()-1].to_vec()); }
    let d = rows[0].len(); (ndarray::Array2::from_shape_vec((rows.len(), d), rows.concat()).unwrap(), lab)
}
fn main() {
    for f in ["iris", "wine"] {
        let (x, y) = load(&format!("../shared/datasets/uci/{f}.csv"));
        let t = std::time::Instant::now();
        for r in ursa::eval::table_2_2(x.view(), &y, 3, 200).unwrap() { println!("{f} {:14} {:.3} {:.3}", r.method, r.purity, r.nmi); }
        println!("{:?}", t.elapsed());
    }
}
