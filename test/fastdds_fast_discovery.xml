<?xml version="1.0" encoding="UTF-8"?>
<!-- Fast DDS participant profile for the tests (loaded through FASTRTPS_DEFAULT_PROFILES_FILE by
     conftest.py): 20 initial discovery announcements 50 ms apart instead of a few, so that two processes
     started together find each other in ~0.1 s, and a short lease so that dead test processes are
     forgotten quickly. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="dcubed_test_fast_discovery" is_default_profile="true">
    <rtps>
      <builtin>
        <discovery_config>
          <initialAnnouncements>
            <count>20</count>
            <period><sec>0</sec><nanosec>50000000</nanosec></period>
          </initialAnnouncements>
          <leaseAnnouncement><sec>0</sec><nanosec>500000000</nanosec></leaseAnnouncement>
          <leaseDuration><sec>3</sec><nanosec>0</nanosec></leaseDuration>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
</profiles>
