"""Stand-ins, on this one machine, for the machines a study served from several hosts runs on:
hosts as network namespaces (``netns_hosts``) and a throw-away nginx front with TLS
(``nginx_rig``). The ``hosts`` bench section and the tests of serving use the same ones, so
what the bench measures is what the tests check."""
