"""The paper's gridworld experiment (section 4.1, Table 1): a greedy human trapped by heavy blocks.

``grid`` is the world and its spec, ``assistants`` the assistants (goal inference, empowerment by
counting and by the variance proxy, oracle), ``experiment`` the ``study-server gridworld`` command.
"""
