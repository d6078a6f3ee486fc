fn main() {
    let cli = matr::cli::parse_args();
    if let Err(e) = matr::cli::run(cli) {
        eprintln!("matr: {e}");
        std::process::exit(1);
    }
}
