fn main() {
    let cli = matr::cli::parse_args();
    match matr::cli::run(cli) {
        Ok(finished) => std::process::exit(finished.exit_code()),
        Err(e) => {
            eprintln!("matr: {e}");
            std::process::exit(1);
        }
    }
}
