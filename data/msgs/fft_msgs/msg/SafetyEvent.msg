# Something the operator must know about (topic /events/safety), as the Fleet reported it.
std_msgs/Header header        # stamp: fleet-clock time of the event
string vehicle                # vehicle name ("" for the whole fleet)
string kind                   # e.g. link_lost, geofence_clip, stale_mocap, takeoff_refused
string detail
string data_json              # the event's data dict, as JSON ("{}" if none)
string source                 # "fleet": reported by the backend (Fleet.events); "run": made by the
                              # run loop (safety monitor, damage); "": not known
