<?xml version="1.0" encoding="UTF-8" ?>
<!-- Used by the tests (tests/conftest.py): a SIGKILLed node leaves the DDS graph after 6 s
     instead of Fast DDS's default 20 s, so the fault tests wait less for its ghost.  Users
     can do the same with FASTRTPS_DEFAULT_PROFILES_FILE=<this file>. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="short_lease" is_default_profile="true">
    <rtps>
      <builtin>
        <discovery_config>
          <leaseDuration><sec>6</sec></leaseDuration>
          <leaseAnnouncement><sec>1</sec></leaseAnnouncement>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
</profiles>
