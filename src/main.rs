fn main() {
    println!("checkvla {}", env!("CARGO_PKG_VERSION"));
}
