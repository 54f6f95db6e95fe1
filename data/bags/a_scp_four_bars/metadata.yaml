rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data:
    fft.backend: sim
    fft.clock_step_s: '0.004166666666666667'
    fft.experiment_file: "# Experiment A of the paper (Section V-A, Fig. 4-5): SCP
      path planning, planned once, offline.\n# Four quadrotors stand outside the corners
      of a square of four vertical wooden bars (1600 mm\n# sides) and each must reach
      the outside of the opposite corner, so all four cross the square at\n# once.
      Rcol 350 mm between vehicles, 500 mm from a bar's axis (the paper's values).\n\
      # Not given by the paper, chosen here: the room (6 m x 6 m x 3 m), the flight
      altitude (1.0 m),\n# the start/goal points (2.3 m from the square's centre along
      the diagonals), Umax 2 m/s^2 and\n# Vmax 1 m/s (comfortable for a 250 mm PX4-class
      quadrotor indoors), 50 steps of 0.2 s.\nname = \"a_scp_four_bars\"\ndescription
      = \"SCP: 4 vehicles cross a square of 4 bars (paper experiment A)\"\nmode =
      \"scp\"\nseed = 1\naltitude_m = 1.0\nsetpoint_rate_hz = 50.0\nsettle_s = 2.0\n\
      \n[room]\nlo_m = [-3.0, -3.0, 0.0]\nhi_m = [3.0, 3.0, 3.0]\n\n[[bars]]\nposition_m
      = [0.8, 0.8]\n[[bars]]\nposition_m = [-0.8, 0.8]\n[[bars]]\nposition_m = [-0.8,
      -0.8]\n[[bars]]\nposition_m = [0.8, -0.8]\n\n[vehicles]\nmodel = \"px4_250\"\
      \ncount = 4\nnames = [\"cf1\", \"cf2\", \"cf3\", \"cf4\"]\nstart = \"given\"\
      \nstart_positions_m = [[1.6, 1.6, 0.0], [-1.6, 1.6, 0.0], [-1.6, -1.6, 0.0],
      [1.6, -1.6, 0.0]]\ngoals_m = [[-1.6, -1.6, 1.0], [1.6, -1.6, 1.0], [1.6, 1.6,
      1.0], [-1.6, 1.6, 1.0]]\ngoal_tolerance_m = 0.03\nurls = [\"udpin://0.0.0.0:14540\"\
      , \"udpin://0.0.0.0:14541\", \"udpin://0.0.0.0:14542\", \"udpin://0.0.0.0:14543\"\
      ]\n\n[vicon]\nrate_hz = 100.0\nlatency_s = 0.02\njitter_s = 0.002\nposition_noise_m
      = 0.0005\ndropout_probability = 0.01\n\n[radio]\nlatency_s = 0.01\nloss_probability
      = 0.01\n\n[planner]\numax = 2.0\nvmax = 1.0\nrcol = 0.35\nobstacle_radius =
      0.5\ndt = 0.2\nsteps = 50\nsolver = \"daqp\"\nmax_iters = 15\n\n[outputs]\n\
      timelapse = false\nvideo = false\ntimelapse_exposures = 6\n"
    fft.experiment_name: a_scp_four_bars
    fft.project_version: fft-replica 0.1.0 (7c2774c315cc)
    fft.seed: '1'
    fft.simulated: 'true'
    fft.time_origin_ns: '0'
    fft.vehicles: cf1,cf2,cf3,cf4
  duration:
    nanoseconds: 19100000000
  files:
  - duration:
      nanoseconds: 19100000000
    message_count: 14733
    path: bag.mcap
    starting_time:
      nanoseconds_since_epoch: 0
  message_count: 14733
  relative_file_paths:
  - bag.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 0
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 1
    topic_metadata:
      name: /run/info
      offered_qos_profiles: ''
      serialization_format: cdr
      type: fft_msgs/msg/RunInfo
      type_description_hash: 
        RIHS01_6c96ed149bfe98b598eafd4ceb5f2fd25d394e365727297922d7f8d4ac99b65c
  - message_count: 1889
    topic_metadata:
      name: /vicon/cf1/cf1
      offered_qos_profiles: ''
      serialization_format: cdr
      type: geometry_msgs/msg/TransformStamped
      type_description_hash: 
        RIHS01_0a241f87d04668d94099cbb5ba11691d5ad32c2f29682e4eb5653424bd275206
  - message_count: 1892
    topic_metadata:
      name: /vicon/cf2/cf2
      offered_qos_profiles: ''
      serialization_format: cdr
      type: geometry_msgs/msg/TransformStamped
      type_description_hash: 
        RIHS01_0a241f87d04668d94099cbb5ba11691d5ad32c2f29682e4eb5653424bd275206
  - message_count: 1890
    topic_metadata:
      name: /vicon/cf3/cf3
      offered_qos_profiles: ''
      serialization_format: cdr
      type: geometry_msgs/msg/TransformStamped
      type_description_hash: 
        RIHS01_0a241f87d04668d94099cbb5ba11691d5ad32c2f29682e4eb5653424bd275206
  - message_count: 1896
    topic_metadata:
      name: /vicon/cf4/cf4
      offered_qos_profiles: ''
      serialization_format: cdr
      type: geometry_msgs/msg/TransformStamped
      type_description_hash: 
        RIHS01_0a241f87d04668d94099cbb5ba11691d5ad32c2f29682e4eb5653424bd275206
  - message_count: 600
    topic_metadata:
      name: /cf1/setpoint
      offered_qos_profiles: ''
      serialization_format: cdr
      type: fft_msgs/msg/Setpoint
      type_description_hash: 
        RIHS01_67b104bc9faa736627d22a29494e326799336a9a36967170b7f32d8189a3c3f5
  - message_count: 600
    topic_metadata:
      name: /cf2/setpoint
      offered_qos_profiles: ''
      serialization_format: cdr
      type: fft_msgs/msg/Setpoint
      type_description_hash: 
        RIHS01_67b104bc9faa736627d22a29494e326799336a9a36967170b7f32d8189a3c3f5
  - message_count: 600
    topic_metadata:
      name: /cf3/setpoint
      offered_qos_profiles: ''
      serialization_format: cdr
      type: fft_msgs/msg/Setpoint
      type_description_hash: 
        RIHS01_67b104bc9faa736627d22a29494e326799336a9a36967170b7f32d8189a3c3f5
  - message_count: 600
    topic_metadata:
      name: /cf4/setpoint
      offered_qos_profiles: ''
      serialization_format: cdr
      type: fft_msgs/msg/Setpoint
      type_description_hash: 
        RIHS01_67b104bc9faa736627d22a29494e326799336a9a36967170b7f32d8189a3c3f5
  - message_count: 1
    topic_metadata:
      name: /cf1/plan
      offered_qos_profiles: ''
      serialization_format: cdr
      type: fft_msgs/msg/PlannedTrajectory
      type_description_hash: 
        RIHS01_63e9263079c0a4a6b4c681b0d1ab750047f83277bdf1730ad35ce77373fc07b3
  - message_count: 112
    topic_metadata:
      name: /cf1/status
      offered_qos_profiles: ''
      serialization_format: cdr
      type: fft_msgs/msg/VehicleStatus
      type_description_hash: 
        RIHS01_1caf0284cadad2d2698635fb1d6a94b5f67c5a47381e83053f1a6b49e3788727
  - message_count: 1
    topic_metadata:
      name: /cf2/plan
      offered_qos_profiles: ''
      serialization_format: cdr
      type: fft_msgs/msg/PlannedTrajectory
      type_description_hash: 
        RIHS01_63e9263079c0a4a6b4c681b0d1ab750047f83277bdf1730ad35ce77373fc07b3
  - message_count: 112
    topic_metadata:
      name: /cf2/status
      offered_qos_profiles: ''
      serialization_format: cdr
      type: fft_msgs/msg/VehicleStatus
      type_description_hash: 
        RIHS01_1caf0284cadad2d2698635fb1d6a94b5f67c5a47381e83053f1a6b49e3788727
  - message_count: 1
    topic_metadata:
      name: /cf3/plan
      offered_qos_profiles: ''
      serialization_format: cdr
      type: fft_msgs/msg/PlannedTrajectory
      type_description_hash: 
        RIHS01_63e9263079c0a4a6b4c681b0d1ab750047f83277bdf1730ad35ce77373fc07b3
  - message_count: 112
    topic_metadata:
      name: /cf3/status
      offered_qos_profiles: ''
      serialization_format: cdr
      type: fft_msgs/msg/VehicleStatus
      type_description_hash: 
        RIHS01_1caf0284cadad2d2698635fb1d6a94b5f67c5a47381e83053f1a6b49e3788727
  - message_count: 1
    topic_metadata:
      name: /cf4/plan
      offered_qos_profiles: ''
      serialization_format: cdr
      type: fft_msgs/msg/PlannedTrajectory
      type_description_hash: 
        RIHS01_63e9263079c0a4a6b4c681b0d1ab750047f83277bdf1730ad35ce77373fc07b3
  - message_count: 112
    topic_metadata:
      name: /cf4/status
      offered_qos_profiles: ''
      serialization_format: cdr
      type: fft_msgs/msg/VehicleStatus
      type_description_hash: 
        RIHS01_1caf0284cadad2d2698635fb1d6a94b5f67c5a47381e83053f1a6b49e3788727
  - message_count: 1908
    topic_metadata:
      name: /run/mocap_times
      offered_qos_profiles: ''
      serialization_format: cdr
      type: fft_msgs/msg/MocapTimes
      type_description_hash: 
        RIHS01_8b5ab21bfd2c37d0ecd908476fc34022f0a0e6c8e17c0ce036a3cef3cabe1e07
  - message_count: 0
    topic_metadata:
      name: /guidance/psg
      offered_qos_profiles: ''
      serialization_format: cdr
      type: fft_msgs/msg/PsgDecision
      type_description_hash: 
        RIHS01_fb398ffb7fd8538d485fd246ec280e08e33a633d1258da028da72e3cb9eb53fd
  - message_count: 4
    topic_metadata:
      name: /events/safety
      offered_qos_profiles: ''
      serialization_format: cdr
      type: fft_msgs/msg/SafetyEvent
      type_description_hash: 
        RIHS01_81956383248d53de939f63c46ebc92ef81485caf9693b2104dc12719d787c7b6
  - message_count: 0
    topic_metadata:
      name: /events/infeasible
      offered_qos_profiles: ''
      serialization_format: cdr
      type: fft_msgs/msg/InfeasibleEvent
      type_description_hash: 
        RIHS01_1fc7ce19bca290d612c5ef95d4dc88fce6f39039d0ad646eb167fade5b70bce6
  - message_count: 600
    topic_metadata:
      name: /truth/cf1/state
      offered_qos_profiles: ''
      serialization_format: cdr
      type: fft_msgs/msg/TruthState
      type_description_hash: 
        RIHS01_459ce655aa78046f691b082a8aac0b3430aa115ca06fca3fcfdd6d4e6d4a23db
  - message_count: 600
    topic_metadata:
      name: /truth/cf2/state
      offered_qos_profiles: ''
      serialization_format: cdr
      type: fft_msgs/msg/TruthState
      type_description_hash: 
        RIHS01_459ce655aa78046f691b082a8aac0b3430aa115ca06fca3fcfdd6d4e6d4a23db
  - message_count: 600
    topic_metadata:
      name: /truth/cf3/state
      offered_qos_profiles: ''
      serialization_format: cdr
      type: fft_msgs/msg/TruthState
      type_description_hash: 
        RIHS01_459ce655aa78046f691b082a8aac0b3430aa115ca06fca3fcfdd6d4e6d4a23db
  - message_count: 600
    topic_metadata:
      name: /truth/cf4/state
      offered_qos_profiles: ''
      serialization_format: cdr
      type: fft_msgs/msg/TruthState
      type_description_hash: 
        RIHS01_459ce655aa78046f691b082a8aac0b3430aa115ca06fca3fcfdd6d4e6d4a23db
  - message_count: 0
    topic_metadata:
      name: /truth/contacts
      offered_qos_profiles: ''
      serialization_format: cdr
      type: fft_msgs/msg/Contact
      type_description_hash: 
        RIHS01_93f92c7094a59b3ce4efb1a2d604b307858ff571a81e9fcbbfe611b79c55ad7d
  - message_count: 1
    topic_metadata:
      name: /run/end
      offered_qos_profiles: ''
      serialization_format: cdr
      type: fft_msgs/msg/RunEnd
      type_description_hash: 
        RIHS01_3f0ce312455cb085c00d71f1b371b0c314473fa3ad0a85f19394417619f76ba7
  version: 8
