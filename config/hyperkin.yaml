# Parameters of the hyperkin node (hyperkin_ros/node/params.py), with their defaults.
# The key /** applies them to the node whatever its name and namespace (__ns:=/robot1).
#   hyperkin_node --ros-args --params-file config/hyperkin.yaml
#   ros2 run hyperkin_ros hyperkin_node --ros-args --params-file $(ros2 pkg prefix hyperkin_ros)/share/hyperkin_ros/config/hyperkin.yaml
# "run time" = can be changed with `ros2 param set` / set_parameters while running
# (invalid values are refused with a reason); the others are read at start-up.
/**:
  ros__parameters:
    # --- robot model, in this order of precedence (run time: robot_description, urdf_path)
    robot_description: ""          # URDF XML string (as robot_state_publisher takes it)
    urdf_path: ""                  # URDF file path
    use_bundled_model: false       # true: the bundled iiwa 7 (config/urdf/iiwa7.urdf); the demo sets it
    robot_description_topic: robot_description  # else: follow this std_msgs/String topic (transient
    #                                local, relative to the namespace; a new URDF replaces the model,
    #                                a bad one is refused); "" = don't subscribe
    robot_description_timeout: 2.0 # [s] nothing on the topic by then: the bundled iiwa 7 with a WARN
    #                                (a description arriving later replaces it); 0 = wait forever
    # --- fields
    order: 3                       # derivative order n >= 1 (1 velocity, 2 +acceleration, 3 +jerk, ...)
    links: []                      # run time; links to publish; [] = every URDF link except the root
    # --- inputs (remapping with --ros-args -r also works)
    joint_jet_topic: joint_jet           # hyperkin_msgs/JointJet, relative to the namespace; "" disables
    joint_states_topic: joint_states     # sensor_msgs/JointState (derivatives estimated); "" disables
    frame_prefix: ""               # prefix of every published frame id (as robot_state_publisher's)
    time_jump_reset: 1.0           # [s] a stamp further back than this restarts the stream state (bag loop, sim reset)
    joint_states:
      max_age: 0.1                 # [s] joints split over several JointStates: each merged sample needs every joint at most this old
    # --- jerk limits [m/s^3], run time
    jerk_limit: 0.0                # global limit for every link; 0 or .inf = no limit
    jerk_limits:                   # per link; 0 = use jerk_limit, .inf = no limit for this link
      iiwa_link_0: 0.0             # (declared for every link of the loaded model; entries for
      iiwa_link_1: 0.0             #  links of another robot are simply unused)
      iiwa_link_2: 0.0
      iiwa_link_3: 0.0
      iiwa_link_4: 0.0
      iiwa_link_5: 0.0
      iiwa_link_6: 0.0
      iiwa_link_7: 0.0
      iiwa_link_ee: 0.0
    # --- RViz markers (run time)
    publish_markers: true          # ~/markers: arrows of velocity/acceleration/jerk at each link origin
    marker_max_rate: 30.0          # [Hz] at most this many MarkerArrays per second (0: one per sample)
    marker_time_scale: 0.1         # arrow length = |d^j o/dt^j| * scale^j  [s]
    # --- QoS (keep-last)
    qos:                           # (also: qos_overrides.<topic>.subscription/publisher.reliability, depth, ...)
      input_reliability: reliable  # JointJet: reliable | best_effort (JointState is best effort: connects to both)
      input_depth: 500             # 0.5 s at 1 kHz: a stall of the node up to that long loses no input
      output_reliability: reliable
      output_depth: 500            # a reliable reader may fall 0.5 s behind at 1 kHz
    # --- JointState derivative estimator (run time: a change answers the held samples first)
    estimator:
      window: 0                    # 0 = self-tuned (window, degree and sigma per joint from the data's
      #                              noise); N >= degree + 1: a fixed causal polynomial fit of N samples
      degree: 0                    # a fixed window's polynomial degree; 0 = same as order (exact for degree <= it)
      timeout: 0.1                 # [s] a longer gap between stamps restarts the fit; a pause this long
      #                              answers the held samples (delay) with the one-sided fit (a timer)
      use_velocity: true           # fit JointState.velocity too (and publish it as the 1st derivative)
      delay: 0.05                  # [s] self-tuned fit: each sample's outputs wait until samples this much
      #                              later have arrived (fitted on both sides; stamped with the sample's own
      #                              stamp); 0 = causal at the newest sample; at most 2048 samples are held.
      #                              Measured worst-link max_jerk error over DDS on the issue-15 1 kHz noisy
      #                              streams, all outputs: 1.4 % at 0.05, 8.9 % at 0 (bench_estimation --node)
      time_base: auto              # auto | stamps (true sample times) | uniform (periodic clock, jittered stamps)
    limit_confidence: 0.0          # run time; exceeded when max_jerk - limit_confidence * max_jerk_sigma > limit
    #                                (0: max_jerk itself; 2: over the limit for sure at ~2 sigma)
    # --- jerk bounds
    bounds:
      capsule_radius: 0.05         # [m] fallback capsule of links without geometry but with child joints
      point_radius: 0.0            # [m] ball about the origin of links with neither (tool/TCP frames; 0: the point)
      max_mesh_bytes: 67108864     # 64 MiB: a larger mesh file refuses the model before it is read
      max_mesh_vertices: 4000000   # more vertices in one mesh refuse the model (binary STL: from its header)
    # --- misc
    max_batch: 10                  # JointJets already queued are computed together, up to this many
    #                                (capped at qos.output_depth: a batch is published as a burst)
    diagnostics_period: 1.0        # [s] /diagnostics period
    diagnostics:
      warn_reject_ratio: 0.05      # WARN when more than this share of a period's samples is rejected (run time)
      stale_timeout: 1.0           # [s] WARN when input stopped this long after having arrived (run time)
    warn_throttle: 1.0             # [s] min time between two warnings of the same rejection reason (run time)
    executor: events               # events (rclpy.experimental.EventsExecutor) | single (SingleThreadedExecutor)
