# Entry points (see README): `make serve`, `make test` (the whole suite, what .ci/run runs) and
# `make test-fast` (all but the browser and slow tiers). Each creates or refreshes .venv/ first.
VENV  := .venv
PY    := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
# Test processes (pytest-xdist). Most tests wait on servers, browsers and subprocesses rather than
# compute, so more processes than the machine's two cores shorten the run; the tests of a module
# with a played-study fixture stay in one process (--dist loadgroup, marked in tests/conftest.py),
# which plays it once.
TEST_WORKERS ?= 4
PYTEST := $(VENV)/bin/pytest -n $(TEST_WORKERS) --dist loadgroup --durations=25

.PHONY: serve test test-fast lint bench screenshots clean-venv

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# constraints.txt is the lock: a fresh install gets exactly the versions we tested.
	$(PY) -m pip install -q -c constraints.txt -e ".[test,cluster]"
	touch $(STAMP)

serve: $(STAMP)
	$(VENV)/bin/study-server serve

# The whole suite: the fast tier, the real-browser tests (`browser`) and the trainings and
# subprocess studies (`slow`), in parallel; then, alone, the verdicts on timing (`quiet`).
test: $(STAMP)
	bash scripts/ensure-chromium.sh
	bash scripts/ensure-nginx.sh
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(PYTEST) -m "not quiet"
	$(VENV)/bin/pytest -m quiet

# Everything not marked `browser` or `slow`: a few minutes, for while you work.
test-fast: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(PYTEST) -m "not browser and not slow"

bench: $(STAMP)
	$(VENV)/bin/study-server bench

# docs/screenshots/*.png: what a participant sees at each step, and the experimenter's monitor
# (a real browser, the real server).
screenshots: $(STAMP)
	bash scripts/ensure-chromium.sh
	STUDY_SCREENSHOTS=1 $(VENV)/bin/pytest tests/test_participant_pages.py \
		tests/test_open_link_pages.py tests/test_monitor.py -k screenshots
	STUDY_SCREENSHOTS=1 $(VENV)/bin/pytest tests/test_refused_pages.py \
		tests/test_break_page.py::test_a_copilot_still_loading_is_named_on_the_break_page_and_the_monitor_row \
		tests/test_open_link_pages.py::test_a_participant_who_closes_the_page_after_the_survey_has_finished_with_the_code
	STUDY_SCREENSHOTS=1 $(VENV)/bin/pytest tests/test_replay_web.py -k stored_layout

clean-venv:
	rm -rf $(VENV)
