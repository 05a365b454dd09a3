//! The `furrow` command-line tool.

fn main() {
    println!("furrow");
}
