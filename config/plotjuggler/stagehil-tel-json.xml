<?xml version='1.0' encoding='UTF-8'?>
<!--
  PlotJuggler (3.x) layout for a stagehil daemon's decimated telemetry, topic tel.json
  (docs/protocol.md, Topic tel.json; docs/scope.md, PlotJuggler).

  Open: plotjuggler -l config/plotjuggler/stagehil-tel-json.xml   (or Layout > Load)
  and answer Yes to "Start the previously used streaming plugin? ZMQ Subscriber".

  The ZMQ Subscriber keeps its connection settings in PlotJuggler's own settings, not in a
  layout; its dialog opens on start and remembers what it was given. Enter once:
    Connect, tcp://   address 127.0.0.1   port 5555   (the daemon's [telemetry] pub)
    Message Protocol  JSON, "use field as timestamp if available": t
    Topics            tel.json   (never empty: the binary tel batches would be read as JSON)
  Every series is then tel.json/<field> of the daemon's rows, with t (s, the loop's clock)
  as time.
-->
<root>
 <tabbed_widget name="Main Window" parent="main_window">
  <Tab tab_name="tracking" containers="1">
   <Container>
    <DockSplitter orientation="-" count="3" sizes="0.4;0.3;0.3">
     <DockArea name="reference yd_um and position y_um (um)">
      <plot style="Lines" mode="TimeSeries" flip_x="false" flip_y="false" line_width="1.0">
       <range left="0.000000" right="10.000000" bottom="0.000000" top="55.000000"/>
       <limitY/>
       <curve name="tel.json/yd_um" color="#7f7f7f"/>
       <curve name="tel.json/y_um" color="#1f77b4"/>
      </plot>
     </DockArea>
     <DockArea name="tracking error e_um = y_um - yd_um (um)">
      <plot style="Lines" mode="TimeSeries" flip_x="false" flip_y="false" line_width="1.0">
       <range left="0.000000" right="10.000000" bottom="-0.100000" top="0.100000"/>
       <limitY/>
       <curve name="tel.json/e_um" color="#ff7f0e"/>
      </plot>
     </DockArea>
     <DockArea name="piezo voltage u_v (V)">
      <plot style="Lines" mode="TimeSeries" flip_x="false" flip_y="false" line_width="1.0">
       <range left="0.000000" right="10.000000" bottom="0.000000" top="100.000000"/>
       <limitY/>
       <curve name="tel.json/u_v" color="#2ca02c"/>
      </plot>
     </DockArea>
    </DockSplitter>
   </Container>
  </Tab>
  <Tab tab_name="hysteresis" containers="1">
   <Container>
    <DockSplitter orientation="-" count="1" sizes="1">
     <DockArea name="hysteresis: y_um (um) against u_v (V)">
      <plot style="Lines" mode="XYPlot" flip_x="false" flip_y="false" line_width="1.0">
       <range left="0.000000" right="100.000000" bottom="0.000000" top="55.000000"/>
       <limitY/>
       <curve name="tel.json/[u_v;y_um]" curve_x="tel.json/u_v" curve_y="tel.json/y_um" color="#d62728"/>
      </plot>
     </DockArea>
    </DockSplitter>
   </Container>
  </Tab>
  <currentTabIndex index="0"/>
 </tabbed_widget>
 <use_relative_time_offset enabled="1"/>
 <streaming_buffer_size value="10"/>
 <!-- - - - - - - - - - - - - - - -->
 <Plugins>
  <plugin ID="ZMQ Subscriber"/>
 </Plugins>
 <!-- - - - - - - - - - - - - - - -->
 <previouslyLoaded_Datafiles/>
 <previouslyLoaded_Streamer name="ZMQ Subscriber"/>
 <!-- - - - - - - - - - - - - - - -->
 <customMathEquations/>
 <snippets/>
</root>
