import numpy as np

from ctrl_world_ros.ros.observation_sync import ObservationSync, RobotState


def test_observations_are_matched_by_stamp_within_the_tolerance():
    sync = ObservationSync(('exterior_1', 'wrist'), tolerance_ns=10)
    state = RobotState(np.zeros(7), 0.0)
    for stamp in (100, 200, 300):
        sync.add_state(stamp, state)
    sync.add_image('exterior_1', 100, 'e100')
    sync.add_image('wrist', 105, 'w105')
    sync.add_image('exterior_1', 200, 'e200')
    sync.add_image('exterior_1', 300, 'e300')
    sync.add_image('wrist', 285, 'w285')  # 15 ns off: too far from 300
    latest = sync.latest()
    assert (latest.stamp_ns, dict(latest.images)) == (100, {'exterior_1': 'e100',
                                                            'wrist': 'w105'})
    assert sync.latest(min_stamp_ns=101) is None  # 200 and 300 lack the wrist
    sync.add_image('wrist', 295, 'w295')
    assert sync.latest(min_stamp_ns=101).images == {'exterior_1': 'e300', 'wrist': 'w295'}
    assert sync.latest_state_ns() == 300
    assert ObservationSync((), 10).latest() is None
    joints_only = ObservationSync((), 10)
    joints_only.add_state(7, state)
    assert joints_only.latest().stamp_ns == 7
