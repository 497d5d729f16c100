<openpnp-machine>
   <!-- A machine.xml in OpenPnP 2's structure (written for the tests of calib.openpnp):
        a GcodeAsyncDriver on a serial port, X Y Z C axes, one head with one nozzle, a
        down-looking OpenCvCamera, an up-looking OpenPnpCaptureCamera, a vacuum sense. -->
   <machine class="org.openpnp.machine.reference.ReferenceMachine" speed="1.0">
      <axes>
         <axis class="org.openpnp.machine.reference.axis.ReferenceControllerAxis" id="AXS_X" name="X" type="X" driver-id="DRV1" letter="X" backlash-compensation-method="None" backlash-speed-factor="0.1" soft-limit-low-enabled="true" soft-limit-high-enabled="true" safe-zone-low-enabled="false" safe-zone-high-enabled="false">
            <home-coordinate value="0.0" units="Millimeters"/>
            <backlash-offset value="0.0" units="Millimeters"/>
            <soft-limit-low value="0.0" units="Millimeters"/>
            <soft-limit-high value="300.0" units="Millimeters"/>
            <safe-zone-low value="0.0" units="Millimeters"/>
            <safe-zone-high value="0.0" units="Millimeters"/>
            <feedrate-per-second value="250.0" units="Millimeters"/>
            <acceleration-per-second-2 value="2000.0" units="Millimeters"/>
            <jerk-per-second-3 value="0.0" units="Millimeters"/>
            <resolution>1.0E-4</resolution>
         </axis>
         <axis class="org.openpnp.machine.reference.axis.ReferenceControllerAxis" id="AXS_Y" name="Y" type="Y" driver-id="DRV1" letter="Y" backlash-compensation-method="None" backlash-speed-factor="0.1" soft-limit-low-enabled="true" soft-limit-high-enabled="true" safe-zone-low-enabled="false" safe-zone-high-enabled="false">
            <home-coordinate value="0.0" units="Millimeters"/>
            <backlash-offset value="0.0" units="Millimeters"/>
            <soft-limit-low value="0.0" units="Millimeters"/>
            <soft-limit-high value="250.0" units="Millimeters"/>
            <safe-zone-low value="0.0" units="Millimeters"/>
            <safe-zone-high value="0.0" units="Millimeters"/>
            <feedrate-per-second value="250.0" units="Millimeters"/>
            <acceleration-per-second-2 value="2000.0" units="Millimeters"/>
            <jerk-per-second-3 value="0.0" units="Millimeters"/>
            <resolution>1.0E-4</resolution>
         </axis>
         <axis class="org.openpnp.machine.reference.axis.ReferenceControllerAxis" id="AXS_Z" name="Z" type="Z" driver-id="DRV1" letter="Z" backlash-compensation-method="None" backlash-speed-factor="0.1" soft-limit-low-enabled="true" soft-limit-high-enabled="true" safe-zone-low-enabled="true" safe-zone-high-enabled="true">
            <home-coordinate value="0.0" units="Millimeters"/>
            <backlash-offset value="0.0" units="Millimeters"/>
            <soft-limit-low value="-30.0" units="Millimeters"/>
            <soft-limit-high value="0.0" units="Millimeters"/>
            <safe-zone-low value="-2.0" units="Millimeters"/>
            <safe-zone-high value="0.0" units="Millimeters"/>
            <feedrate-per-second value="50.0" units="Millimeters"/>
            <acceleration-per-second-2 value="500.0" units="Millimeters"/>
            <jerk-per-second-3 value="0.0" units="Millimeters"/>
            <resolution>1.0E-4</resolution>
         </axis>
         <axis class="org.openpnp.machine.reference.axis.ReferenceControllerAxis" id="AXS_C" name="C" type="Rotation" driver-id="DRV1" letter="A" backlash-compensation-method="None" backlash-speed-factor="0.1" limit-rotation="true" wrap-around-rotation="false" soft-limit-low-enabled="false" soft-limit-high-enabled="false" safe-zone-low-enabled="false" safe-zone-high-enabled="false">
            <home-coordinate value="0.0" units="Millimeters"/>
            <backlash-offset value="0.0" units="Millimeters"/>
            <soft-limit-low value="-180.0" units="Millimeters"/>
            <soft-limit-high value="180.0" units="Millimeters"/>
            <safe-zone-low value="0.0" units="Millimeters"/>
            <safe-zone-high value="0.0" units="Millimeters"/>
            <feedrate-per-second value="3600.0" units="Millimeters"/>
            <acceleration-per-second-2 value="20000.0" units="Millimeters"/>
            <jerk-per-second-3 value="0.0" units="Millimeters"/>
            <resolution>1.0E-4</resolution>
         </axis>
         <axis class="org.openpnp.machine.reference.axis.ReferenceVirtualAxis" id="AXS_ZCAM" name="ZCam" type="Z">
            <home-coordinate value="0.0" units="Millimeters"/>
         </axis>
         <axis class="org.openpnp.machine.reference.axis.ReferenceVirtualAxis" id="AXS_RCAM" name="RotationCam" type="Rotation">
            <home-coordinate value="0.0" units="Millimeters"/>
         </axis>
      </axes>
      <heads>
         <head class="org.openpnp.machine.reference.ReferenceHead" id="H1" name="H1">
            <nozzles>
               <nozzle class="org.openpnp.machine.reference.ReferenceNozzle" axis-X-id="AXS_X" axis-Y-id="AXS_Y" axis-Z-id="AXS_Z" axis-rotation-id="AXS_C" id="N1" name="N1" pick-dwell-milliseconds="50" place-dwell-milliseconds="50" current-nozzle-tip-id="NT1" changer-enabled="false" enable-dynamic-safe-z="false" version="200">
                  <compatible-nozzle-tip-ids class="java.util.ArrayList">
                     <string>NT1</string>
                  </compatible-nozzle-tip-ids>
                  <head-offsets units="Millimeters" x="31.0" y="-4.5" z="-12.0" rotation="0.0"/>
                  <vacuum-sense-actuator-name>VAC1</vacuum-sense-actuator-name>
                  <vacuum-actuator-name>VAC1</vacuum-actuator-name>
                  <blow-off-actuator-name>BLOW1</blow-off-actuator-name>
               </nozzle>
            </nozzles>
            <actuators>
               <actuator class="org.openpnp.machine.reference.ReferenceActuator" id="VAC1" name="VAC1" value-type="Boolean" driver-id="DRV1" coordinated-before-actuate="true" coordinated-after-actuate="false" coordinated-before-read="true" index="0">
                  <head-offsets units="Millimeters" x="0.0" y="0.0" z="0.0" rotation="0.0"/>
               </actuator>
               <actuator class="org.openpnp.machine.reference.ReferenceActuator" id="BLOW1" name="BLOW1" value-type="Boolean" driver-id="DRV1" coordinated-before-actuate="true" index="0">
                  <head-offsets units="Millimeters" x="0.0" y="0.0" z="0.0" rotation="0.0"/>
               </actuator>
               <actuator class="org.openpnp.machine.reference.ReferenceActuator" id="LIGHT_TOP" name="TOP_LIGHT" value-type="Boolean" driver-id="DRV1" index="0">
                  <head-offsets units="Millimeters" x="0.0" y="0.0" z="0.0" rotation="0.0"/>
               </actuator>
            </actuators>
            <cameras>
               <camera class="org.openpnp.machine.reference.camera.OpenCvCamera" axis-X-id="AXS_X" axis-Y-id="AXS_Y" axis-Z-id="AXS_ZCAM" axis-rotation-id="AXS_RCAM" id="CAM_TOP" name="Top" looking="Down" settle-method="FixedTime" settle-time-ms="250" rotation="0.0" flip-x="false" flip-y="false" offset-x="0" offset-y="0" crop-width="0" crop-height="0" scale-width="0" scale-height="0" deinterlace="false" light-actuator-id="LIGHT_TOP" device-index="0" preferred-width="640" preferred-height="480">
                  <units-per-pixel units="Millimeters" x="0.0198" y="0.0201" z="-10.0" rotation="0.0"/>
                  <vision-provider class="org.openpnp.machine.reference.vision.OpenCvVisionProvider"/>
                  <head-offsets units="Millimeters" x="0.0" y="0.0" z="0.0" rotation="0.0"/>
                  <calibration enabled="false">
                     <camera-matrix length="9">0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0</camera-matrix>
                     <distortion-coefficients length="5">0.0, 0.0, 0.0, 0.0, 0.0</distortion-coefficients>
                  </calibration>
               </camera>
            </cameras>
            <park-location units="Millimeters" x="280.0" y="240.0" z="0.0" rotation="0.0"/>
         </head>
      </heads>
      <feeders>
         <feeder class="org.openpnp.machine.reference.feeder.ReferenceStripFeeder" id="F1" name="Strip 1" enabled="true" part-id="R0603-1K" tape-type="WhitePaper" vision-enabled="true" feed-count="0">
            <location units="Millimeters" x="0.0" y="0.0" z="-10.0" rotation="0.0"/>
            <reference-hole-location units="Millimeters" x="138.715" y="88.244" z="-10.0" rotation="0.0"/>
            <last-hole-location units="Millimeters" x="139.057" y="84.226" z="-10.0" rotation="0.0"/>
            <part-pitch value="4.0" units="Millimeters"/>
            <tape-width value="8.0" units="Millimeters"/>
         </feeder>
      </feeders>
      <cameras>
         <camera class="org.openpnp.machine.reference.camera.OpenPnpCaptureCamera" id="CAM_BOT" name="Bottom" looking="Up" settle-method="FixedTime" settle-time-ms="250" rotation="90.0" flip-x="false" flip-y="true" offset-x="0" offset-y="0" crop-width="0" crop-height="0" scale-width="0" scale-height="0" deinterlace="false" light-actuator-id="LIGHT_BOT" unique-id="/dev/video2" format-id="3">
            <units-per-pixel units="Millimeters" x="0.025" y="0.025" z="0.0" rotation="0.0"/>
            <vision-provider class="org.openpnp.machine.reference.vision.OpenCvVisionProvider"/>
            <head-offsets units="Millimeters" x="150.0" y="40.0" z="-22.0" rotation="0.0"/>
         </camera>
      </cameras>
      <actuators>
         <actuator class="org.openpnp.machine.reference.ReferenceActuator" id="LIGHT_BOT" name="BOTTOM_LIGHT" value-type="Boolean" driver-id="DRV1" index="0">
            <head-offsets units="Millimeters" x="0.0" y="0.0" z="0.0" rotation="0.0"/>
         </actuator>
      </actuators>
      <drivers>
         <driver class="org.openpnp.machine.reference.driver.GcodeAsyncDriver" id="DRV1" name="GcodeAsyncDriver" motion-control-type="ModeratedConstantAcceleration" communications="serial" connection-keep-alive="false" units="Millimeters" max-feed-rate="0" timeout-milliseconds="5000" connect-wait-time-milliseconds="3000" visual-homing-enabled="false" backslash-escaped-characters-enabled="false" remove-comments="true" compress-gcode="false" logging-gcode="false" supporting-pre-move="false" using-letter-variables="true" infinity-timeout-milliseconds="60000" writer-polling-interval="100" writer-queue-timeout="60000" max-commands-queued="1000" confirmation-flow-control="true" reported-location-confirmation="true">
            <serial line-ending-type="LF" port-name="/dev/ttyUSB0" baud="115200" flow-control="Off" data-bits="Eight" stop-bits="One" parity="None" set-dtr="false" set-rts="false" name="SerialPortCommunications"/>
            <tcp line-ending-type="LF" ip-address="localhost" port="23" name="TcpCommunications"/>
            <simulated line-ending-type="LF"/>
            <homing-fiducial-location units="Millimeters" x="0.0" y="0.0" z="0.0" rotation="0.0"/>
            <command type="COMMAND_CONFIRM_REGEX">
               <text><![CDATA[^ok.*]]></text>
            </command>
            <command type="COMMAND_ERROR_REGEX">
               <text><![CDATA[^error.*]]></text>
            </command>
            <command type="CONNECT_COMMAND">
               <text><![CDATA[G21 ; millimetres]]></text>
               <text><![CDATA[G90 ; absolute positioning]]></text>
            </command>
            <command type="HOME_COMMAND">
               <text><![CDATA[$H ; home all axes]]></text>
            </command>
            <command type="MOVE_TO_COMMAND">
               <text><![CDATA[G1 {X:X%.4f} {Y:Y%.4f} {Z:Z%.4f} {A:A%.4f} {FeedRate:F%.2f}]]></text>
            </command>
            <command type="MOVE_TO_COMPLETE_COMMAND">
               <text><![CDATA[G4 P0 ; wait for the moves to finish]]></text>
            </command>
            <command head-mountable-id="VAC1" type="ACTUATE_BOOLEAN_COMMAND">
               <text><![CDATA[{True:M8}{False:M9} ; vacuum valve]]></text>
            </command>
            <command head-mountable-id="BLOW1" type="ACTUATE_BOOLEAN_COMMAND">
               <text><![CDATA[{True:M7}{False:M9}]]></text>
            </command>
            <command head-mountable-id="LIGHT_TOP" type="ACTUATE_BOOLEAN_COMMAND">
               <text><![CDATA[{True:M62 P1}{False:M63 P1}]]></text>
            </command>
            <command head-mountable-id="VAC1" type="ACTUATOR_READ_COMMAND">
               <text><![CDATA[M66 P0 L0 ; read the vacuum switch into #5399]]></text>
               <text><![CDATA[$#=5399]]></text>
            </command>
            <command head-mountable-id="VAC1" type="ACTUATOR_READ_REGEX">
               <text><![CDATA[^\[PARAM:5399=(?<Value>-?\d+(\.\d+)?)\].*]]></text>
            </command>
         </driver>
      </drivers>
      <nozzle-tips>
         <nozzle-tip class="org.openpnp.machine.reference.ReferenceNozzleTip" id="NT1" name="NT1" pick-dwell-milliseconds="0" place-dwell-milliseconds="0">
            <changer-start-location units="Millimeters" x="0.0" y="0.0" z="0.0" rotation="0.0"/>
            <changer-mid-location units="Millimeters" x="0.0" y="0.0" z="0.0" rotation="0.0"/>
            <changer-mid-location-2 units="Millimeters" x="0.0" y="0.0" z="0.0" rotation="0.0"/>
            <changer-end-location units="Millimeters" x="0.0" y="0.0" z="0.0" rotation="0.0"/>
            <calibration angle-subdivisions="6" allow-misdetections="0" angle-start="-180.0" angle-stop="180.0" excenter-ratio="0.25" enabled="false" runout-compensation-algorithm="ModelCameraOffsetAffine" version="2.1" recalibration-trigger="NozzleTipChangeInJob">
               <runout-compensation-lookup class="java.util.HashMap">
                  <entry>
                     <string>N1</string>
                     <runout-compensation class="org.openpnp.machine.reference.ReferenceNozzleTipCalibration$ModelBasedRunoutCameraOffsetCompensation" center-x="0.012" center-y="-0.008" radius="0.051" phase-shift="12.5" units="Millimeters" peak-error="0.009" rms-error="0.006"/>
                  </entry>
               </runout-compensation-lookup>
               <offset-threshold-length value="0.5" units="Millimeters"/>
               <calibration-Z-offset value="0.0" units="Millimeters"/>
            </calibration>
            <method-part-on>Absolute</method-part-on>
            <vacuum-level-part-on-low>0.5</vacuum-level-part-on-low>
            <vacuum-level-part-on-high>1.5</vacuum-level-part-on-high>
            <method-part-off>Absolute</method-part-off>
            <vacuum-level-part-off-low>-0.5</vacuum-level-part-off-low>
            <vacuum-level-part-off-high>0.4</vacuum-level-part-off-high>
         </nozzle-tip>
      </nozzle-tips>
      <part-alignments>
         <part-alignment class="org.openpnp.machine.reference.vision.ReferenceBottomVision" enabled="true" pre-rotate="true" max-vision-passes="3" max-angular-offset="10.0"/>
      </part-alignments>
   </machine>
</openpnp-machine>
