# One vehicle's link and health as the ground station saw it (topic /<vehicle>/status).
std_msgs/Header header        # stamp: fleet-clock time of the query
string vehicle
string link                   # "connected" or "lost"
bool armed
bool in_air
string mode                   # backend flight mode name, e.g. offboard, hold, land
float64 mocap_age_s           # age of the latest motion-capture sample (inf if never seen)
bool healthy
