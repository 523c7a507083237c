# nr_reloc: `make test` and `make demo` bootstrap everything they need on first use.
.PHONY: setup test demo bench clean

setup:
	@scripts/bootstrap.sh

# The import contracts (.importlinter) first: a layer violation fails the build before any test runs.
test: setup
	@scripts/env.sh lint-imports --no-cache
	@scripts/env.sh python -m pytest -q -ra test

demo: setup
	@scripts/env.sh nr-reloc demo

bench: setup
	@for b in bench/bench_*.py; do echo "== $$b"; scripts/env.sh python $$b || exit 1; done

clean:
	rm -rf build install log build.log
