//! `pipeline --help` and every subcommand's help, read as a user reads them:
//! each command listed has a one-line description, `pipeline CMD --help`
//! opens with that same line, nested command groups (bag, jobs, shards,
//! report, eval) list theirs too, and a description sits on the command it
//! describes (the SQL text on `query`, the reasoning benchmark on `eval`).

mod common;

use common::*;

/// (name, description) of the "Commands:" section of a help text.
fn commands(help: &str) -> Vec<(String, String)> {
    help.lines()
        .skip_while(|l| !l.starts_with("Commands:"))
        .skip(1)
        .take_while(|l| l.starts_with("  "))
        .filter_map(|l| {
            let l = l.trim_start();
            let (name, rest) = l.split_once(' ')?;
            Some((name.to_string(), rest.trim().to_string()))
        })
        .filter(|(name, _)| name != "help")
        .collect()
}

fn help(args: &[&str]) -> String {
    let mut a = args.to_vec();
    a.push("--help");
    let o = run(&a);
    assert!(o.status.success(), "{}", text(&o));
    String::from_utf8(o.stdout).unwrap()
}

fn check_group(path: &[&str]) -> usize {
    let top = help(path);
    let cmds = commands(&top);
    assert!(
        !cmds.is_empty(),
        "`pipeline {}` lists no commands:\n{top}",
        path.join(" ")
    );
    let mut n = 0;
    for (name, desc) in &cmds {
        assert!(
            !desc.is_empty(),
            "`pipeline {} {name}` has no description",
            path.join(" ")
        );
        let mut sub = path.to_vec();
        sub.push(name);
        let h = help(&sub);
        let first = h.lines().next().unwrap_or("");
        assert!(
            desc.starts_with(first.trim_end_matches('.')) || first.starts_with(desc.as_str()),
            "`pipeline {}`: listed as {desc:?}, its own help opens with {first:?}",
            sub.join(" ")
        );
        n += 1;
        if !commands(&h).is_empty() {
            n += check_group(&sub);
        }
    }
    n
}

#[test]
fn every_command_has_its_own_one_line_help() {
    let n = check_group(&[]);
    assert!(n >= 25, "only {n} commands checked");
    let cmds = commands(&help(&[]));
    let desc = |name: &str| {
        cmds.iter()
            .find(|(n, _)| n == name)
            .map(|(_, d)| d.clone())
            .unwrap_or_else(|| panic!("no `{name}` command"))
    };
    assert!(desc("query").contains("SQL"), "query: {}", desc("query"));
    assert!(desc("eval").contains("reasoning"), "eval: {}", desc("eval"));
    assert!(
        desc("fit-tokenizer").contains("PCA"),
        "{}",
        desc("fit-tokenizer")
    );
}
