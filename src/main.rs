use clap::Parser;

fn main() {
    let cli = matr::cli::Cli::parse();
    if let Err(e) = matr::cli::run(cli) {
        eprintln!("matr: {e}");
        std::process::exit(1);
    }
}
